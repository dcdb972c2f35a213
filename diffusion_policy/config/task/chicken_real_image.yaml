# Real cell (UR10e + three RealSense D435 + Arduino jaws), image observations. Cameras are
# listed in shape_meta: adding or removing one is a change here, not in code. The paper's
# training table (600 epochs; batch 32 diffusion, 128 IBC, 64 LSTM-GMM) is what the
# train_<policy>_image configs default to. There are no in-training rollouts on the real cell.
name: chicken_real_image
dataset_path: data/demos/chicken_real.zarr
image_shape: [3, 96, 96]

shape_meta:
  obs:
    eye_in_hand_rgb: {shape: "${task.image_shape}", type: rgb}
    left_rgb: {shape: "${task.image_shape}", type: rgb}
    right_rgb: {shape: "${task.image_shape}", type: rgb}
    robot_joint_pos: {shape: [6], type: low_dim}
    jaw_state: {shape: [2], type: low_dim}
  action: {shape: [5]}

dataset:
  _target_: diffusion_policy.dataset.replay_dataset.ReplayDataset
  zarr_path: ${task.dataset_path}
  shape_meta: ${task.shape_meta}
  horizon: ${horizon}
  n_obs_steps: ${n_obs_steps}
  n_action_steps: ${n_action_steps}
  val_ratio: 0.04
  seed: 42
  max_train_episodes: null

env_runner: null
