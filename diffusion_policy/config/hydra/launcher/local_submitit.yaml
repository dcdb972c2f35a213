# @package hydra.launcher
# Sweep jobs as local subprocesses through submitit (the SLURM launcher's code path without a
# cluster; used by tests/test_sweep.py). Job logs: <sweep dir>/.submitit/<job id>/.
defaults:
  - submitit_local
timeout_min: 60
nodes: 1
tasks_per_node: 1   # one training process per job
cpus_per_task: 1
gpus_per_node: 0
mem_gb: 4
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
