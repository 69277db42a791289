# TensorBoard, Weights & Biases and MLflow together (each option sets its own key, so they compose;
# any two also work on the command line: logger=[wandb,mlflow]).
defaults:
  - tensorboard
  - wandb
  - mlflow
