# The real cell: UR10e over ur_rtde, three RealSense D435/D415, the jaw-valve board over USB.
# `robot` (top level of demo_real/eval_real) picks real hardware or the simulated stand-in.
robot: ${robot}
control_hz: 10
n_obs_steps: 2
obs_hw: [96, 96]
cameras:                      # serials: rs-enumerate-devices -s (docs/hardware.md)
  - {key: eye_in_hand_rgb, serial: null, width: 640, height: 480, fps: 30}
  - {key: left_rgb, serial: null, width: 640, height: 480, fps: 30}
  - {key: right_rgb, serial: null, width: 640, height: 480, fps: 30}
ur10e:
  ip: 192.168.1.102
  frequency_hz: 250           # 500 allowed on e-Series
  lookahead_s: 0.1
  gain: 300
  max_speed_mps: 0.3
  max_accel_mps2: 1.5
  workspace_low_m: [0.3, -0.6, 0.005]
  workspace_high_m: [1.0, 0.6, 0.9]
  tcp_offset: [0.0, 0.0, 0.20, 0.0, 0.0, 0.0]   # flange -> jaw centre
  payload_kg: 4.0                               # dual-jaw pneumatic gripper
  payload_cog_m: [0.0, 0.0, 0.08]
  watchdog_timeout_s: 0.5      # no command for this long: the controller holds position
  rtde_watchdog_hz: 10         # robot side: the UR stops the script if servo cycles stop arriving (0: off)
  tool_rotvec: [3.14159265, 0.0, 0.0]           # tool down, as the pendant shows it (rx, ry, rz)
  orientation_tolerance_deg: 5.0                # further off at start-up: servoing refused until homed
  home_joints_rad: null        # REQUIRED for homing: the 6 joint angles of a safe tool-down pose inside the workspace (pendant, Move tab)
  home_speed_rad_s: 0.35       # homing moveJ, leading joint (20 deg/s)
  home_accel_rad_s2: 0.5
  rt_priority: 0               # SCHED_FIFO priority of the controller process (e.g. 80; needs rtprio permission; 0: off)
jaws: {port: null, serial_number: null}         # null: found by USB VID:PID
home_pos_m: [0.62, 0.0, 0.30]
rehang: {}                    # RehangConfig fields: set shackle_pos_m for your line
sim_hardware:                 # robot=sim only
  seed: 0
  unlock_delay_s: 5.0
  cell: {}
