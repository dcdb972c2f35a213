# Simulated cell, low-dim observations: joint positions + jaw state + the sim's oracle leg
# keypoints (sim-only keys, never needed by image policies).
name: chicken_sim_lowdim
dataset_path: data/demos/chicken_sim.zarr

shape_meta:
  obs:
    robot_joint_pos: {shape: [6], type: low_dim}
    jaw_state: {shape: [2], type: low_dim}
    oracle_leg_keypoints: {shape: [6], type: low_dim}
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
