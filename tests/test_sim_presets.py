"""Named sim presets (config/sim_preset/): what they expand to, that command-line flags win over
them, and that a bad file is one line naming it."""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

import pytest

from diffusion_policy.common.config import dotlist_overrides
from diffusion_policy.control.scripted_expert import add_expert_args, expert_kwargs
from diffusion_policy.env.sim.cell import SimCellConfig
from diffusion_policy.env.sim.presets import (add_preset_arg, apply_preset, available_presets,
                                              cell_items, load_preset)

ROOT = Path(__file__).resolve().parents[1]


def _parse(argv):
    p = argparse.ArgumentParser()
    p.add_argument("--cell", action="append", default=[])
    add_expert_args(p)
    add_preset_arg(p)
    args = p.parse_args(argv)
    apply_preset(args)
    return args


def test_every_shipped_preset_loads_and_round_trips_through_the_cell_flags():
    assert "fast" in available_presets()
    for name in available_presets():
        p = load_preset(name)
        assert dotlist_overrides(cell_items(p)) == p["cell"]  # --cell items read back the same
        SimCellConfig.from_dict(p["cell"])  # a valid cell


def test_the_fast_preset_expands_to_its_cell_and_expert_and_flags_win():
    args = _parse(["--preset", "fast"])
    cell = dotlist_overrides(args.cell)
    assert cell == load_preset("fast")["cell"]
    assert cell["rehang"]["profile"] == "timed" and cell["supply_pressure_mpa"] == 0.6
    assert expert_kwargs(args) == {"speed_scale": 4.0, "pace": "brisk", "grasp_height": "lower_hock",
                                   "touchdown_speed_mps": 0.1, "pad_clearance_m": 0.002}
    args = _parse(["--preset", "fast", "--cell", "supply_pressure_mpa=0.4", "--expert-speed", "2",
                   "--expert-grasp-height", "higher_hock"])
    cell = dotlist_overrides(args.cell)
    assert cell["supply_pressure_mpa"] == 0.4 and cell["osc_kp"] == 1000.0
    kw = expert_kwargs(args)
    assert kw["speed_scale"] == 2.0 and kw["grasp_height"] == "higher_hock" and kw["pace"] == "brisk"
    # without --preset nothing changes: the defaults, cell v3's expert and cell
    args = _parse([])
    assert args.cell == [] and expert_kwargs(args) == {}


def _cell_and_expert(preset: dict):
    """The cell config and the expert's settings a preset gives on top of the defaults."""
    import dataclasses

    from diffusion_policy.control.scripted_expert import DEFAULTS

    args = _parse(["--preset", preset["path"]])
    cell = SimCellConfig.from_dict(dotlist_overrides(args.cell))
    return (cell.to_dict(), dataclasses.asdict(cell.rehang_config()),
            {**DEFAULTS, **expert_kwargs(args)})


def test_cell_v3s_defaults_are_the_fast_preset_and_the_v2_preset_restores_v2():
    import dataclasses

    from diffusion_policy.action import RehangConfig
    from diffusion_policy.control.scripted_expert import DEFAULTS, ScriptedExpert
    from diffusion_policy.env.sim_protocol import CELL_VERSION

    assert CELL_VERSION == 3
    default = SimCellConfig()
    fast_cell, fast_rehang, fast_expert = _cell_and_expert(load_preset("fast"))
    # the fast preset writes the defaults out: the same cell, rehang and expert, key for key
    assert fast_rehang == dataclasses.asdict(default.rehang_config())
    assert {k: v for k, v in fast_cell.items() if k != "rehang"} == {
        k: v for k, v in SimCellConfig.from_dict({}).to_dict().items() if k != "rehang"}
    assert fast_expert == DEFAULTS
    agent = ScriptedExpert(seed=3)
    assert (agent.speed_scale, agent.pace, agent.grasp_height, agent.touchdown_speed_mps,
            agent.pad_clearance_m) == (4.0, "brisk", "lower_hock", 0.1, 0.002)
    # the v2 preset: cell v2's values, every one cell v3 changed
    v2_cell, v2_rehang, v2_expert = _cell_and_expert(load_preset("v2"))
    assert (v2_cell["osc_kp"], v2_cell["max_step_m"], v2_cell["target_interpolation"],
            v2_cell["supply_pressure_mpa"], tuple(v2_cell["workspace_low_m"])) == (
        300.0, 0.05, "step", 0.4, (0.3, -0.6, 0.005))
    # v2's rehang: the cell's shackle geometry and speeds over RehangConfig's own defaults
    geometry = {k: fast_rehang[k] for k in ("shackle_pos_m", "transfer_z_m", "entry", "approach_offset_m",
                                            "hook_clearance_m", "lift_m", "withdraw_up_m",
                                            "max_speed_mps", "max_accel_mps2", "release_dwell_s")}
    assert v2_rehang == dataclasses.asdict(RehangConfig(**geometry))
    assert v2_expert == dict(speed_scale=1.0, pace="operator", grasp_height="higher_hock",
                             touchdown_speed_mps=None, pad_clearance_m=None)
    # the same for Python callers: the preset's cell and the expert's keywords
    from diffusion_policy.env.sim.presets import merge_cell, preset_settings

    cell, expert = preset_settings("v2")
    assert cell == load_preset("v2")["cell"] and {**DEFAULTS, **expert} == v2_expert
    merged = merge_cell(cell, {"exemplar": "chi_3", "rehang": {"hook_dwell_s": 0.2}})
    assert merged["rehang"]["hook_dwell_s"] == 0.2 and merged["rehang"]["profile"] == "segments"
    assert cell["rehang"]["hook_dwell_s"] == 0.5  # merged into a copy


def test_none_turns_the_touchdown_cap_and_pad_floor_off_and_bad_numbers_are_refused():
    kw = expert_kwargs(_parse(["--expert-touchdown-speed", "none", "--expert-pad-clearance", "0.004"]))
    assert kw == {"touchdown_speed_mps": None, "pad_clearance_m": 0.004}
    with pytest.raises(SystemExit, match="--expert-touchdown-speed must be positive"):
        expert_kwargs(_parse(["--expert-touchdown-speed", "0"]))
    with pytest.raises(SystemExit):  # argparse: not a number
        _parse(["--expert-pad-clearance", "low"])


def test_a_bad_preset_is_one_line_naming_the_file(tmp_path):
    with pytest.raises(SystemExit, match="no such preset.*fast"):
        load_preset("fastest")
    bad = tmp_path / "p.yaml"
    for text, says in [("cell: {osc_kp: 1000}\nexpert: {speedy: 3}\n", r"p\.yaml.*unknown: speedy"),
                       ("cell: {rehang: {profile: wobbly}}\n", r"p\.yaml: key 'cell'.*profile"),
                       ("cel: {}\n", "top-level keys"),
                       ("real_cell: {ur10e: {max_speed_mps: -1}}\n",
                        r"p\.yaml: key 'real_cell'.*max_speed_mps"),
                       ("real_cell: {control_rate: 10}\n", r"p\.yaml: key 'real_cell'.*control_rate")]:
        bad.write_text(text)
        with pytest.raises(SystemExit, match=says):
            load_preset(str(bad))


def test_a_presets_real_cell_settings_go_before_the_real_set_flags(tmp_path):
    """``real_cell:`` is what the same cell asks of the real stack: ``cycle_time.py --real-cell``
    takes it as ``--real-set`` items, and a ``--real-set`` flag given too wins."""
    f = tmp_path / "p.yaml"
    f.write_text("cell: {osc_kp: 1000}\nreal_cell: {ur10e: {max_speed_mps: 0.8, blend_window_s: 0.1}}\n")
    p = argparse.ArgumentParser()
    p.add_argument("--cell", action="append", default=[])
    p.add_argument("--real-set", action="append", default=[])
    add_expert_args(p)
    add_preset_arg(p)
    args = p.parse_args(["--preset", str(f), "--real-set", "ur10e.max_speed_mps=0.5"])
    apply_preset(args)
    assert dotlist_overrides(args.real_set) == {"ur10e": {"max_speed_mps": 0.5, "blend_window_s": 0.1}}
    args = _parse(["--preset", str(f)])  # a command without --real-set is left as it was
    assert not hasattr(args, "real_set")


def test_the_speed_sweep_under_a_preset_keeps_each_points_speed_and_the_flags_on_top(monkeypatch, tmp_path):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import cycle_time as ct

    monkeypatch.setitem(sys.modules, "cycle_time", ct)
    spec = importlib.util.spec_from_file_location("rehang_speed_sweep", ROOT / "benchmarks" / "rehang_speed_sweep.py")
    sweep = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sweep)
    seen = []

    def fake_run_agent(target, ns):
        seen.append((ns.cell_cfg, ct.expert_kwargs(ns)))
        return "scripted", [{"exemplar": "chi_1", "seed": 1, "success": True, "pads_above_hock_m": {}}], 0.0

    monkeypatch.setattr(ct, "run_agent", fake_run_agent)
    monkeypatch.setattr(sweep, "_plot", lambda rows, path: None)
    assert sweep.main(["--preset", "fast", "--scales", "0.5,1.0", "--n", "1", "--out", str(tmp_path),
                       "--cell", "rehang.hook_dwell_s=0.3", "--expert-touchdown-speed", "0.05"]) == 0
    (seg, kw0), (half, kw1), (full, _) = seen
    assert seg["rehang"]["profile"] == "segments" and seg["osc_kp"] == 1000.0  # the reference point
    assert half["rehang"]["speed_scale"] == 0.5 and full["rehang"]["speed_scale"] == 1.0
    assert half["rehang"]["swing_period_s"] == 0.9  # the preset's shaping
    assert half["rehang"]["entry_speed_mps"] == 0.5 and half["supply_pressure_mpa"] == 0.6
    assert seg["rehang"]["hook_dwell_s"] == half["rehang"]["hook_dwell_s"] == 0.3  # --cell on top
    assert kw0 == kw1 and kw1["speed_scale"] == 4.0 and kw1["touchdown_speed_mps"] == 0.05
    rec = json.loads((tmp_path / "sweep.json").read_text())
    assert rec["preset"] == "fast" and rec["expert_touchdown_speed_mps"] == 0.05
    assert rec["expert_kwargs"]["pad_clearance_m"] == 0.002 and rec["expert_kwargs"]["speed_scale"] == 4.0
