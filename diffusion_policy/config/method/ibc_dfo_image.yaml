# @package _global_
# config/train_ibc_dfo_image.yaml as a group option, so a sweep can vary the policy together with
# its own settings (horizon, observation steps, batch size, EMA): see config/sweep_ablation.yaml.
defaults:
  - /train_ibc_dfo_image
