# Settings shared by every config/train_<policy>_<obs>.yaml (not meant to be run on its own).
# A train config picks a task and a policy group and overrides what differs (batch size, EMA).
horizon: 16
n_obs_steps: 2
n_action_steps: 8
shape_meta: ${task.shape_meta}

dataloader:
  batch_size: 64
  num_workers: 4
  pin_memory: true          # only takes effect on CUDA
  persistent_workers: true  # only when num_workers > 0
  drop_last: false
val_dataloader:
  batch_size: 64
  num_workers: 2
  pin_memory: true
  persistent_workers: true
  drop_last: false

optimizer:  # AdamW
  lr: 1.0e-4
  betas: [0.95, 0.999]
  eps: 1.0e-8
  weight_decay: 1.0e-6
  fused: auto               # auto | true | false: fused AdamW kernel (same update, one pass over the weights)

ema:  # EMA of the weights, used for validation, rollouts and the shipped checkpoint
  enabled: false
  update_after_step: 0
  inv_gamma: 1.0
  power: 0.75
  min_value: 0.0
  max_value: 0.9999

training:
  device: auto              # cuda when present, else cpu
  seed: 42
  num_epochs: 600
  lr_scheduler: cosine      # any diffusers.optimization.get_scheduler name
  lr_warmup_steps: 500
  gradient_accumulate_every: 1
  grad_clip_norm: null      # e.g. 1.0 to clip the global gradient norm
  resume: false             # true: continue hydra.run.dir from checkpoints/latest.ckpt
  val_every: 1              # epochs; 0 disables (the last epoch always validates)
  rollout_every: 50         # epochs; 0 disables in-training rollouts
  checkpoint_every: 10      # epochs (the last epoch is always saved)
  action_mse_batches: 1     # validation batches used for predict_action vs demonstration MSE
  max_train_steps: null     # cap optimizer steps per epoch (debugging)
  max_val_steps: null       # cap validation batches (debugging)
  stop_at_epoch: null       # leave after this epoch with a checkpoint (time-limited jobs)
  max_wall_s: null          # leave after the epoch that passes this many seconds, with a checkpoint
  progress: true            # tqdm bars
  mixed_precision: "no"     # no | bf16 | fp16: autocast on CUDA through accelerate (refused on CPU)
  gemm_conv_grad: auto      # auto | true | false: GEMM convolution weight gradients (CPU only; same math)
  num_threads: null         # torch CPU threads (null: one per core); 1 beside another job on 2 cores
  ddp_timeout_s: 1800       # multi-process runs: how long ranks wait on rank 0 (validation, rollouts)
  ddp_find_unused_parameters: false  # true if a policy has parameters its loss does not use

logging:
  mode: offline             # online | offline | disabled (WANDB_MODE overrides)
  project: chicgrasp
  name: ${name}_${task.name}
  group: null
  tags: ["${name}", "${task.name}"]

checkpoint:
  save_last: true           # checkpoints/latest.ckpt, the resume point
  topk:
    monitor_key: val_loss   # any logged epoch metric, e.g. dev/success_rate with mode max
    mode: min
    k: 3

hydra:
  job:
    chdir: false
  run:
    dir: data/outputs/${now:%Y.%m.%d}/${now:%H.%M.%S}_${name}_${task.name}
  sweep:
    dir: data/outputs/multirun/${now:%Y.%m.%d}/${now:%H.%M.%S}_${name}_${task.name}
    subdir: ${hydra.job.num}
