# rl-train's root config. Groups pick the algorithm, exploration noise, network and task;
# every key is typed by rl_cli/config/schema.py. Override anything on the command line: rl-train algo=ddpg seed=3
defaults:
  - train_schema
  - noise: gaussian     # before algo, as replay: an algorithm may select its own (sac noise=none, td7 LAP)
  - replay: uniform     # prioritized: rows drawn by the priorities an algorithm hands back (td7's LAP)
  - algo: td3
  - network: mlp
  - env: hopper
  - logger: tensorboard  # trackers beside TensorBoard: logger=wandb | mlflow | many | [wandb,mlflow]
  - _self_
  - experiment: null
  - hparams_search: null

seed: 0
device: auto          # auto | cpu | cuda
threads: null         # torch intra-op threads; null follows the machine's load (up to torch's default)
compile: false        # torch.compile the losses (same maths; compile time vs steady-state speed)
precision: fp32       # fp32 | bf16: bf16 matrix products in the updates (CPUs with AMX/AVX512-BF16, CUDA)
total_steps: 1000000  # environment steps, summed over vectorised envs
learning_starts: 25000  # uniform-random warm-up steps before the first update

eval:
  every: 5000         # env steps between deterministic evaluations
  episodes: 10
  seed_offset: 10000  # the eval env's seeds are seed + seed_offset + episode index
  record_video: false # also render the first eval episode into TensorBoard (Images tab, animated GIF)
  video_size: 160     # pixels, square

checkpoint:
  every: 50000
  keep: 2             # step_<N>.pt files kept (last.pt links the newest)
  replay_buffer: true # save the buffer beside each checkpoint (false: smaller files, inexact resume)

log:
  every: 1000         # env steps between rows of train.csv / TensorBoard points
  progress: true      # live bar on a terminal, plain lines otherwise

resume: null          # auto (newest valid checkpoint in this run dir, else fresh) | <run dir> | <file.pt>

hydra:
  output_subdir: null       # rl-train writes .hydra/ itself, once the run dir is known to be this run's
  help:                     # what rl-train --help prints around the groups and the config
    app_name: rl-train
    header: |
      rl-train: train DDPG, TD3, SAC or TD7 on a gymnasium task; choose with group=option, override with key=value.
        rl-train algo=sac env=halfcheetah seed=1          one run (outputs/runs/<date>_<algo>_<env>_seed<N>/)
        rl-train -m algo=td3,ddpg seed=0,1,2              a sweep (outputs/multirun/<date>/)
        rl-train env=hopper resume=auto hydra.run.dir=D   continue a run from its newest checkpoint
        rl-train experiment=td3_fujimoto env=ant --cfg job   show the composed config, run nothing
    footer: |
      Every key is typed and range-checked before anything runs. Hydra's own options: rl-train --hydra-help
  callbacks:
    sweep_index:            # index.csv at the sweep root: job, status, final return, overrides
      _target_: rl_cli.sweeps.index.SweepIndex
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S}_${algo.name}_${env.name}_seed${seed}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${job_dirname:${hydra.job.num}}  # number + swept keys (not resume, threads, log.*, ...); all: index.csv
  job:
    config:
      override_dirname:
        kv_sep: "="
        item_sep: ","
