# LSTM-GMM (robomimic BC-RNN-GMM recipe) on chicken_sim_image.
defaults:
  - train_common
  - task: chicken_sim_image
  - policy: lstm_gmm
  - _self_

name: train_lstm_gmm_image

# robomimic: sequences of 10 steps, an observation at every step, one action per call
horizon: 10
n_obs_steps: 10
n_action_steps: 1

policy:
  rnn_hidden_dim: 1000  # robomimic: 1000 for images, 400 for low-dim

optimizer:
  weight_decay: 0.0  # robomimic's BC-RNN uses plain Adam without decay

dataloader:
  batch_size: 64  # the paper's table
val_dataloader:
  batch_size: 64
