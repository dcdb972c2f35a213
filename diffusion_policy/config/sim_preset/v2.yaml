description: >-
  Cell v2's settings on this cell (the defaults up to cell v3): the soft servo with a stepped
  target, the regulator at 0.4 MPa, the 7 rest-to-rest rehang segments at 0.25 m/s with their
  dwells, and the 1x operator-paced expert that centres its pads on the higher hock. The figures
  the README quotes for cell v2 were measured with these settings as the defaults; results files
  record the cell version they ran on. Every key cell v3 changed is listed here with v2's value.
cell:
  osc_kp: 300.0
  max_step_m: 0.05
  target_interpolation: step
  supply_pressure_mpa: 0.4
  workspace_low_m: [0.3, -0.6, 0.005]
  rehang:
    profile: segments
    swing_period_s: null
    swing_axes: xyz
    clear_z_m: null
    blend_m: 0.15
    entry_speed_mps: 0.25
    entry_accel_mps2: 0.3
    entry_start_accel_mps2: null
    hook_dwell_s: 0.5
    plan_margin: 0.9
expert:
  speed: 1.0
  pace: operator
  grasp_height: higher_hock
  touchdown_speed_mps: null
  pad_clearance_m: null
