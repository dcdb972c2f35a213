# @package _global_
# CPU size of the image diffusion policy (train_diffusion_unet_image.yaml):
#   python train.py --config-name=train_diffusion_unet_image +profile=cpu_diffusion_unet
# Changes against the paper's setting, besides the image side (cpu_image.yaml):
#   U-Net [256, 512, 1024] -> [64, 128, 256] (same three levels, FiLM conditioning, kernel 5);
#   batch 32 -> 64 and lr 1e-4 -> 3e-4 (fewer, larger steps: 300 epochs instead of thousands).
# Epochs: on 90 dev episodes the same run scored 83.3 % after 150 epochs, 87.8 % after 200 and
# 91.1 % after 300 (continued from 200, the schedule stretched to 300:
# docs/results/reproduce_cpu_*/dev_ablations/training_budget). This profile's own run, 300 epochs
# and six 30-episode dev rollouts, took 95.3 min alone on the AVX2-only kind and reached 92.0 % /
# 84 % on the test seeds (docs/results/reproduce_cpu_*/README.md).
# Kept: two observation frames, horizon 16, 8 executed actions, DDPM training over 100 steps,
# DDIM inference with 16 steps, EMA.
defaults:
  - cpu_image
policy:
  down_dims: [64, 128, 256]
dataloader:
  batch_size: 64
val_dataloader:
  batch_size: 64
optimizer:
  lr: 3.0e-4
task:
  env_runner:
    n_episodes_per_exemplar: 10   # dev-seed rollouts pick the checkpoint: 30 episodes, not 15
training:
  num_epochs: 300
  lr_warmup_steps: 300
