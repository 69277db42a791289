# TensorBoard event files under <run dir>/tb (the default). They are always written, whatever else is chosen:
# TensorBoard is the local source of truth; the other options add a tracker beside it.
tensorboard: {}
