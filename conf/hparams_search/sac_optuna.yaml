# @package _global_
# Hyper-parameter search for SAC with Optuna (TPE), maximising the final eval return that rl-train returns:
#   rl-train -m algo=sac hparams_search=sac_optuna env=hopper total_steps=300000
# Needs the sweep extra: pip install 'rl-cli[sweep]'. Trials run through the chosen launcher, n_jobs at a time.
defaults:
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: tpe

hydra:
  sweeper:
    direction: maximize
    study_name: sac_${env.name}
    storage: null          # in memory; e.g. sqlite:///optuna.db to share or continue a study
    n_trials: 20
    n_jobs: 1
    max_failure_rate: 1.0  # a failed trial is recorded as failed (index.csv) and the study goes on
    sampler:
      seed: ${seed}
    params:
      algo.lr_actor: tag(log, interval(1e-4, 1e-3))
      algo.lr_critic: tag(log, interval(1e-4, 1e-3))
      algo.lr_alpha: tag(log, interval(1e-4, 1e-3))
      algo.tau: tag(log, interval(0.001, 0.02))
      algo.batch_size: choice(128, 256, 512)
