# Ablation sweep: policy x number of training demonstrations x seed (3 x 3 x 3 = 27 runs).
#   python train.py -m --config-name=sweep_ablation hydra/launcher=slurm
#   python -m diffusion_policy.scripts.aggregate_runs <sweep dir> --metric dev/success_rate
# `method` selects a whole train config (config/method/<policy>_<obs>.yaml includes
# config/train_<policy>_<obs>.yaml), so each policy keeps its own horizon, observation steps,
# batch size and EMA: Hydra cannot sweep --config-name, it can sweep a group. Every run ends
# with a rollout evaluation in the simulated cell on its last epoch; its metrics are in the
# run's summary.json (last_metrics), which the aggregator reads.
defaults:
  - method: diffusion_unet_lowdim
  - _self_

training:
  rollout_every: ${training.num_epochs}  # one evaluation, at the end of the run
  resume: true  # a requeued (preempted / timed-out) job continues from its latest checkpoint

hydra:
  sweep:
    dir: data/outputs/multirun/${now:%Y.%m.%d}/${now:%H.%M.%S}_ablation_${task.name}
    subdir: ${hydra.job.num}
  sweeper:
    params:
      method: diffusion_unet_lowdim,ibc_dfo_lowdim,lstm_gmm_lowdim
      task.dataset.max_train_episodes: 10,25,50
      training.seed: 0,1,2
