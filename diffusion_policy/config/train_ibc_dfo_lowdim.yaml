# Implicit BC (energy MLP, InfoNCE, derivative-free inference) on chicken_sim_lowdim.
defaults:
  - train_common
  - task: chicken_sim_lowdim
  - policy: ibc_dfo
  - _self_

name: train_ibc_dfo_lowdim

# diffusion_policy's IBC setting: two observation frames, one action scored per call
horizon: 2
n_obs_steps: 2
n_action_steps: 1

dataloader:
  batch_size: 128  # the paper's table
val_dataloader:
  batch_size: 128
