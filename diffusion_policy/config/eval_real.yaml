# eval_real.py: run a trained policy on the real cell (robot=sim: simulated hardware), one trial
# at a time; the operator labels each trial; trials.jsonl -> Table I.
defaults:
  - real_cell@cell: ur10e_3cam
  - _self_

robot: real                   # real | sim
checkpoint: ???               # a .ckpt written by train.py
method: null                  # Table I row name; null: the checkpoint's policy name
exemplar: chi_1
n_trials: 10
device: cpu                   # cpu | cuda | cuda:0 ...
policy_overrides: {}          # e.g. {num_inference_steps: 16}
inference: auto               # auto | plain | float32 | bfloat16 | float16: CPU inference (diffusion_policy.accel)
max_pick_time_s: 30.0
stable_k: 3                   # both jaws closed this many steps -> scripted rehang
settle_s: 2.0
steps_per_inference: null     # observe again after this many steps of a chunk (null: the chunk less the worst recent inference time)
action_exec_latency_s: 0.01   # chunk actions due sooner than this when inference ends are dropped
label: operator               # operator (keyboard) | sim (robot=sim: the simulator's verdict)
wait_for_start: true          # press c before each trial (carcass placed, cell clear)
auto_recover: false           # recover protective stops without asking (robot=sim tests)
video: true                   # one MP4 per camera per trial (camera resolution)
keyboard:
  kind: auto                  # auto | terminal | display | script
  script: null
status_every_s: 0.5

hydra:
  run:
    dir: data/outputs/eval_real/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
  output_subdir: null
  help:
    app_name: eval_real.py
    header: "eval_real.py: evaluate a checkpoint on the real cell, operator-labelled trials, Table I (robot=sim: simulated hardware)"
    footer: "Overrides as key=value (e.g. robot=sim operator=alice). Set-up: docs/hardware.md"
