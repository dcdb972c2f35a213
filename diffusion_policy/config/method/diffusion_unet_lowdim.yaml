# @package _global_
# config/train_diffusion_unet_lowdim.yaml as a group option, so a sweep can vary the policy together with
# its own settings (horizon, observation steps, batch size, EMA): see config/sweep_ablation.yaml.
defaults:
  - /train_diffusion_unet_lowdim
