# rl-train's root config. Groups pick the algorithm, exploration noise, network and task;
# every key is typed by rl_cli/schema.py. Override anything on the command line: rl-train algo=ddpg seed=3
defaults:
  - train_schema
  - algo: td3
  - noise: gaussian
  - network: mlp
  - env: hopper
  - _self_
  - experiment: null

seed: 0
device: auto          # auto | cpu | cuda
threads: null         # torch intra-op threads; null keeps torch's default
compile: false        # torch.compile the losses (same maths; compile time vs steady-state speed)
total_steps: 1000000  # environment steps, summed over vectorised envs
learning_starts: 25000  # uniform-random warm-up steps before the first update

eval:
  every: 5000         # env steps between deterministic evaluations
  episodes: 10
  seed_offset: 10000  # the eval env's seeds are seed + seed_offset + episode index

checkpoint:
  every: 50000
  keep: 2             # step_<N>.pt files kept (last.pt links the newest)
  replay_buffer: true # save the buffer beside each checkpoint (false: smaller files, inexact resume)

log:
  every: 1000         # env steps between rows of train.csv / TensorBoard points
  progress: true      # live bar on a terminal, plain lines otherwise

resume: null          # auto (newest valid checkpoint in this run dir, else fresh) | <run dir> | <file.pt>

hydra:
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}_${algo.name}_${env.name}_seed${seed}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    config:
      override_dirname:
        kv_sep: "="
        item_sep: ","
