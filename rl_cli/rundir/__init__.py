"""The run directory: one run per directory, checkpoints, logs (TensorBoard, CSV), trackers, whole-file writes."""
