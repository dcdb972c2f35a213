# @package _global_
# The image task at a size that trains on 2 CPU cores (shared by the cpu_<policy> profiles; not
# meant to be selected alone). Against the paper's setting (three 96x96 cameras, crop 84,
# ResNet-18 at width 64): the cameras render 64x64 and are cropped to 56 (the same 87.5 % window),
# and the ResNet-18 trunk keeps all its layers, strides, GroupNorm and spatial softmax but runs at
# a quarter of the width (16-32-64-128 channels), ~16x less work per image. Measured on an AMD
# EPYC (AVX2, 2 cores): one diffusion training step at batch 64 takes 0.5 s here and would take
# ~40 s at the paper's size (docs/results/reproduce_cpu_*/sizing.md).
task:
  image_shape: [3, 64, 64]
  env_runner:
    cell:
      image_hw: [64, 64]
    n_episodes_per_exemplar: 5   # dev-seed rollouts during training: 15 episodes
policy:
  crop_shape: [56, 56]
  trunk_width: 16
dataloader:
  num_workers: 0   # the store is decoded into memory once: batches are index copies, and worker
  persistent_workers: false   # processes would take cores from the trainer (2-core machine)
val_dataloader:
  num_workers: 0
  persistent_workers: false
training:
  val_every: 5
  checkpoint_every: 10
  rollout_every: 50
checkpoint:
  topk:                        # keep the checkpoints that picked best on the dev seeds
    monitor_key: dev/success_rate   # the in-training rollouts' seed set (task.env_runner.seed_set)
    mode: max
    k: 2
