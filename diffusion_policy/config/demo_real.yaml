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
  script: null                # JSON [[t_s, [vx, vy, vz], [b0, b1]], ...] for device=script
  max_speed_mps: 0.1
  deadzone: 0.1
  device_name: null
keyboard:
  kind: auto                  # auto | terminal | display | script
  script: null                # JSON [[t_s, "keys"], ...] for kind=script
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
