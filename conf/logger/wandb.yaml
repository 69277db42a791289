# Weights & Biases beside TensorBoard (pip install 'rl-cli[wandb]'). WANDB_MODE=offline (or logger.wandb.mode=offline)
# keeps the run under <run dir>/wandb/ for a later `wandb sync`. A sweep's jobs share one group: the sweep dir's name.
wandb:
  project: rl_cli
  entity: null        # null: your W&B default entity
  group: null         # null: the sweep directory's name for a sweep's jobs, none for a single run
  name: null          # null: the run directory's name
  tags: []
  mode: null          # online | offline | disabled; null: W&B's own choice (WANDB_MODE, else online)
