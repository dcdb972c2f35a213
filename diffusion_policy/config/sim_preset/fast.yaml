description: >-
  Cell v3's defaults, written out (the fast cell, measured on cell v2's physics and seeds as an
  opt-in preset before it became the default): the arm's servo stiffened, the jaws' regulator at
  plant air, the timed full-speed rehang rising diagonally once the bird is off the table with a
  quicker slide into the shackle, and a 4x brisk expert that centres its pads on the lower hock,
  keeps them off the table and sets them down gently; plus the real stack's envelope that expert
  needs (real_cell:, opt-in on a robot). Measured in docs/results/fast_preset_5s_v2_amd_epyc_zen1_avx2/.
cell:
  osc_kp: 1000.0              # the OSC's stiffest (robosuite's kp limit): settles on a target in ~0.1 s, not ~0.3 s
  max_step_m: 0.12            # the timed rehang moves up to 0.1 m per 10 Hz step
  target_interpolation: linear  # each step's target ramped, as the real cell's 250 Hz servo does
  supply_pressure_mpa: 0.6    # plant air: 61 N a finger against 41 N (docs/grip_physics.md)
  # a safety floor for any policy (cell v2: 5 mm): no target puts the pads' lower edges (16 mm
  # below the TCP) into the table, which the stiff servo would press on; the expert aims 2 mm higher
  workspace_low_m: [0.3, -0.6, 0.016]
  rehang:
    profile: timed            # one blended, time-optimal move under the UR10e's limits
    speed_scale: 1.0          # the limits themselves: 1 m/s TCP, 2 m/s^2 per axis
    swing_period_s: 0.9       # zero-vibration shaping against the hanging bird's swing ...
    swing_axes: xy            # ... of its horizontal motion only: the rise keeps its own timing
    clear_z_m: 0.6            # straight up to here (the largest bird, 0.47 m long, 13 cm off the table), then one diagonal
    blend_m: 0.3              # the corner there
    entry_speed_mps: 0.5      # the slide into the slots (cell v2: 0.25 m/s, 0.3 m/s^2)
    entry_accel_mps2: 0.8      # its braking: 1.0 grazed the shackle bar (2 mm from the gripper at the hook) in 2 of 90 dev birds
    entry_start_accel_mps2: 1.6  # its start, from rest in front of the slots
    hook_dwell_s: 0.0         # none measured as needed (dev screens): the release follows the set-down
    plan_margin: 0.95         # planned at 95 % of the limits (cell v2: 90 %), then checked at 100 %
expert:
  speed: 4.0
  pace: brisk
  grasp_height: lower_hock
  touchdown_speed_mps: 0.1    # the descent's last 15 mm
  pad_clearance_m: 0.002      # the pads' lower edges at least 2 mm above the table
# the same cell on the real stack (cycle_time.py --real-cell, before its --real-set flags; on the
# robot: eval_real.py cell.ur10e.*). Raise these only as the cell's risk assessment allows.
real_cell:
  ur10e:
    max_speed_mps: 0.8        # the 4x expert's approach moves at up to 0.72 m/s (default cap 0.3)
    max_accel_mps2: 3.0
    blend_window_s: 0.1       # its targets' smoothing (default 2 x 0.3 / 1.5 = 0.4 s trails by 0.2 s)
    path_max_speed_mps: 1.0   # the checked rehang at its planned speed, the UR10e's TCP rating
    path_max_accel_mps2: 4.0  # its 2 m/s^2 per base axis, as a vector (3.5)
