# Actor obs -> hidden... -> act -> tanh; critics [obs, act] -> hidden... -> 1.
hidden_sizes: [256, 256]
activation: relu     # relu | tanh | elu | gelu | silu | leaky_relu
layer_norm: false    # LayerNorm after each hidden linear layer
