# Diffusion policy (conditional 1-D U-Net, DDPM training, DDIM inference) on chicken_sim_image.
defaults:
  - train_common
  - task: chicken_sim_image
  - policy: diffusion_unet
  - _self_

name: train_diffusion_unet_image

dataloader:
  batch_size: 32  # the paper's table (A100); the sim low-dim setting fits far larger batches
val_dataloader:
  batch_size: 32

ema:
  enabled: true
