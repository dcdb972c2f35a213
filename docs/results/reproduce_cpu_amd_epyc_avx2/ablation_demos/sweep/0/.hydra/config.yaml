horizon: 16
n_obs_steps: 2
n_action_steps: 8
shape_meta: ${task.shape_meta}
dataloader:
  batch_size: 64
  num_workers: 0
  pin_memory: true
  persistent_workers: false
  drop_last: false
val_dataloader:
  batch_size: 64
  num_workers: 0
  pin_memory: true
  persistent_workers: false
  drop_last: false
optimizer:
  lr: 0.0003
  betas:
  - 0.95
  - 0.999
  eps: 1.0e-08
  weight_decay: 1.0e-06
  fused: auto
ema:
  enabled: true
  update_after_step: 0
  inv_gamma: 1.0
  power: 0.75
  min_value: 0.0
  max_value: 0.9999
training:
  device: auto
  seed: 0
  num_epochs: 300
  lr_scheduler: cosine
  lr_warmup_steps: 300
  gradient_accumulate_every: 1
  grad_clip_norm: null
  resume: true
  val_every: 5
  rollout_every: 50
  checkpoint_every: 10
  action_mse_batches: 1
  max_train_steps: null
  max_val_steps: null
  stop_at_epoch: null
  max_wall_s: null
  progress: true
  mixed_precision: 'no'
  gemm_conv_grad: auto
  ddp_timeout_s: 1800
  ddp_find_unused_parameters: false
logging:
  mode: offline
  project: chicgrasp
  name: ${name}_${task.name}
  group: null
  tags:
  - ${name}
  - ${task.name}
checkpoint:
  save_last: true
  topk:
    monitor_key: test/success_rate
    mode: max
    k: 2
task:
  name: chicken_sim_image
  dataset_path: data/reproduce_cpu/demos_image64.zarr
  image_shape:
  - 3
  - 64
  - 64
  shape_meta:
    obs:
      eye_in_hand_rgb:
        shape: ${task.image_shape}
        type: rgb
      left_rgb:
        shape: ${task.image_shape}
        type: rgb
      right_rgb:
        shape: ${task.image_shape}
        type: rgb
      robot_joint_pos:
        shape:
        - 6
        type: low_dim
      jaw_state:
        shape:
        - 2
        type: low_dim
    action:
      shape:
      - 5
  dataset:
    _target_: diffusion_policy.dataset.replay_dataset.ReplayDataset
    zarr_path: ${task.dataset_path}
    shape_meta: ${task.shape_meta}
    horizon: ${horizon}
    n_obs_steps: ${n_obs_steps}
    n_action_steps: ${n_action_steps}
    val_ratio: 0.04
    seed: 42
    max_train_episodes: 10
  env_runner:
    _target_: diffusion_policy.env_runner.sim_runner.SimRunner
    cell:
      image_hw:
      - 64
      - 64
      randomization: default
      randomization_overrides: {}
    exemplars:
    - chi_1
    - chi_2
    - chi_3
    n_episodes_per_exemplar: 10
    seed_set: dev
    seed: null
    n_workers: 2
    n_videos: 1
    shape_meta: ${task.shape_meta}
    n_obs_steps: ${n_obs_steps}
    progress: false
policy:
  _target_: diffusion_policy.policy.diffusion_unet.DiffusionUnetPolicy
  shape_meta: ${shape_meta}
  horizon: ${horizon}
  n_obs_steps: ${n_obs_steps}
  n_action_steps: ${n_action_steps}
  num_train_timesteps: 100
  num_inference_steps: 16
  inference_scheduler: ddim
  beta_schedule: squaredcos_cap_v2
  beta_start: 0.0001
  beta_end: 0.02
  prediction_type: epsilon
  clip_sample: true
  clip_sample_range: 1.5
  down_dims:
  - 64
  - 128
  - 256
  kernel_size: 5
  n_groups: 8
  diffusion_step_embed_dim: 128
  cond_predict_scale: true
  crop_shape:
  - 56
  - 56
  share_rgb_model: false
  num_keypoints: 32
  trunk_width: 16
  feature_dim: 64
  channels_last: false
  encoder_autocast: null
  jaw_head: false
  jaw_head_hidden: 512
  jaw_loss_weight: 1.0
  fast_inference: true
name: train_diffusion_unet_image
