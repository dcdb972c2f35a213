# @package hydra.launcher
# Sweep jobs as parallel worker processes on this machine (joblib/loky); n_jobs at a time.
#   python train.py -m --config-name=sweep_ablation hydra/launcher=local_parallel hydra.launcher.n_jobs=4
defaults:
  - joblib
n_jobs: 2
