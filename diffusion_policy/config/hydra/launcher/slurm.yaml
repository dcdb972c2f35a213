# @package hydra.launcher
# Sweep jobs as a SLURM job array through submitit, one GPU per run. Override on the command
# line, e.g. hydra.launcher.partition=a100 hydra.launcher.timeout_min=2880
# hydra.launcher.array_parallelism=8 'hydra.launcher.setup=[source .venv/bin/activate]'.
defaults:
  - submitit_slurm
partition: gpu
timeout_min: 1440          # per run; the paper's 600 epochs take ~12 h on one A100 for images
nodes: 1
tasks_per_node: 1          # one training process per job (multi-GPU jobs: see docs/scale_out.md)
gpus_per_node: 1
cpus_per_task: 8           # dataloader workers + the rollout's simulator processes
mem_gb: 64
array_parallelism: 16      # runs of the array at once
max_num_timeout: 3         # requeue a preempted/timed-out run (training.resume continues it)
setup: []                  # shell lines run before each job, e.g. [source .venv/bin/activate]
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
