# submitit's local executor: each job a separate process with its own log under <sweep>/.submitit, the same
# checkpoint/requeue protocol as on SLURM (USR2 before the time limit), so a sweep can be tried out here first:
#   rl-train -m hydra/launcher=submitit resume=auto seed=0,1
# Needs: pip install 'rl-cli[sweep]'
# The plugin's submitit_local keys, written out (not its schema) so that `setup` can reach the local executor:
# submitit's job controller dies on a Ctrl-C to the terminal's group and SIGKILLs its job a second later; started
# with SIGINT ignored it lets rl-train's parent ask the job to checkpoint instead (README: Failure behaviour).
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
name: ${hydra.job.name}
stderr_to_stdout: false
timeout_min: 1440
cpus_per_task: 1      # also the job's torch threads (threads=null)
gpus_per_node: 0
tasks_per_node: 1
nodes: 1
mem_gb: 4
setup:
  - "trap '' INT TERM"  # the controller's shell ignores INT and TERM; the controller inherits the ignored INT
