# demo_real.py: record SpaceMouse demonstrations on the real cell (robot=sim: simulated hardware).
defaults:
  - real_cell@cell: ur10e_3cam
  - _self_

robot: real                   # real | sim
output: data/demos/chicken_real.zarr
operator: unknown
exemplar: chi_1               # carcass / exemplar id written into each episode's metadata
max_episodes: null            # quit after this many saved episodes
teleop:
  device: spacemouse          # spacemouse | script
  script: null                # device=script: JSON [[t_s, [vx, vy, vz], [b0, b1]], ...], base frame, m/s
  device_name: null           # pyspacemouse name (SpaceMouseCompact, SpaceMouseWireless, ...); null: first found
  poll_hz: 250                # reads per second; the device reports up to ~120 Hz, each read drains them all
  max_speed_mps: 0.1          # TCP speed at full deflection
  deadzone: 0.1               # fraction of full deflection read as zero, per axis
  button_for_jaw: [0, 1]      # buttons toggling the left, right jaw (Compact/Wireless: 0 left, 1 right)
  rotation: locked            # the only mode: the action has no rotation (tool top-down); twists do nothing
  # axes: robot base axis <- signed device axis; `x: "-y"` reads "base +x is the device's -y".
  # Device axes (pyspacemouse AxisConvention.HID_Z_UP) as the operator at the device sees them:
  # +x cap pushed right, +y cap pushed away (toward the screen), +z cap pulled up.
  # Default: the operator stands across the table facing the robot, looking along base -x:
  #   cap away from you -> base -x (toward the robot base)
  #   cap to your right -> base +y
  #   cap pulled up     -> base +z
  # Standing behind the robot, looking the way it reaches (+x): {x: "+y", y: "-x", z: "+z"}.
  # Each base axis x, y, z once, each device axis once, each with its sign.
  axes: {x: "-y", y: "+x", z: "+z"}
keyboard:
  kind: auto                  # auto | terminal | display | script
  script: null                # kind=script: JSON [[t_s, "keys"], ...]; the keys: KEY_HELP in keyboard.py
preview: auto                 # auto (only with a display) | off
video: false                  # full-resolution MP4 per camera per episode, in <output>.videos/
status_every_s: 0.5

hydra:
  run:
    dir: data/outputs/demo_real/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
  output_subdir: null
  help:
    app_name: demo_real.py
    header: "demo_real.py: record SpaceMouse demonstrations on the real cell (robot=sim: simulated hardware)"
    footer: "Overrides as key=value (e.g. robot=sim operator=alice). Set-up: docs/hardware.md"
