"""Named settings of the simulated cell and its scripted expert, one YAML file each under
``config/sim_preset/`` (or any YAML path), so that a long list of ``--cell`` and ``--expert-*``
flags has one name that the demo generator and the cycle-time benchmarks share::

    python benchmarks/cycle_time.py --preset fast --seeds dev --n 30
    python -m diffusion_policy.scripts.generate_sim_demos --preset fast --n 50 --cameras none -o ...

A preset file holds ``cell:`` (sim cell overrides, the keys ``--cell`` takes), ``expert:``
(``speed``, ``pace``, ``grasp_height``, ``touchdown_speed_mps``, ``pad_clearance_m``: the
``--expert-*`` flags) and optionally ``real_cell:`` (real cell config overrides, the keys
``cycle_time.py --real-set`` takes and ``eval_real.py`` reads under ``cell.``: what the same
cell asks of the real stack, e.g. the controller's envelope for a faster expert). Flags
given on the command line win over the preset's. A preset changes no default: without one every
command runs cell v3's defaults (``SimCellConfig``, ``scripted_expert.DEFAULTS``); ``--preset v2``
runs cell v2's settings on this cell, ``--preset fast`` writes v3's defaults out and adds the real
stack's envelope for its expert. An expert key set to null turns that setting off (no touchdown
cap, no pad floor).
"""
from __future__ import annotations

import argparse
from pathlib import Path

EXPERT_KEYS = {"speed": "expert_speed", "pace": "expert_pace", "grasp_height": "expert_grasp_height",
               "touchdown_speed_mps": "expert_touchdown_speed", "pad_clearance_m": "expert_pad_clearance"}


def preset_dir() -> Path:
    from diffusion_policy import CONFIG_DIR

    return CONFIG_DIR / "sim_preset"


def available_presets() -> list[str]:
    return sorted(p.stem for p in preset_dir().glob("*.yaml"))


def load_preset(name: str) -> dict:
    """``{"cell": {...}, "expert": {...}}`` from ``config/sim_preset/<name>.yaml`` or a YAML path;
    a missing file or an unknown key is one line naming the file and the fix."""
    import yaml

    path = Path(name) if name.endswith((".yaml", ".yml")) else preset_dir() / f"{name}.yaml"
    if not path.is_file():
        raise SystemExit(f"error: --preset {name}: no such preset ({path}); use one of "
                         f"{', '.join(available_presets()) or 'none'} or a YAML file's path")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise SystemExit(f"error: preset file {path}: not valid YAML ({e}); fix the file") from None
    if not isinstance(data, dict) or set(data) - {"cell", "expert", "real_cell", "description"}:
        raise SystemExit(f"error: preset file {path}: top-level keys must be among cell, expert, "
                         "real_cell, description (got "
                         f"{sorted(data) if isinstance(data, dict) else data!r})")
    cell, expert = data.get("cell") or {}, data.get("expert") or {}
    real = data.get("real_cell") or {}
    bad = sorted(set(expert) - set(EXPERT_KEYS))
    if not isinstance(cell, dict) or not isinstance(expert, dict) or bad:
        raise SystemExit(f"error: preset file {path}: key 'expert' takes {', '.join(EXPERT_KEYS)}"
                         + (f" (unknown: {', '.join(bad)})" if bad else "")
                         + "; 'cell' and 'expert' are mappings")
    from diffusion_policy.env.sim.cell import SimCellConfig

    try:  # every cell key checked now, by the cell's own validation
        SimCellConfig.from_dict(cell)
    except (ValueError, TypeError) as e:
        raise SystemExit(f"error: preset file {path}: key 'cell': {e}") from None
    if not isinstance(real, dict):
        raise SystemExit(f"error: preset file {path}: key 'real_cell' must be a mapping of real "
                         "cell config keys (config/real_cell/)")
    from diffusion_policy.env.real.real_cell import RealCellConfig
    from diffusion_policy.env.real.ur10e_controller import RobotConfig

    try:  # the real cell's and its controller's own validation (no device is touched)
        RealCellConfig.from_dict(real)
        RobotConfig.from_dict(dict(real.get("ur10e") or {}))
    except (ValueError, TypeError) as e:
        raise SystemExit(f"error: preset file {path}: key 'real_cell': {e}") from None
    return {"name": name, "path": str(path), "cell": cell, "expert": expert, "real_cell": real}


def add_preset_arg(parser: argparse.ArgumentParser) -> None:
    names = ", ".join(available_presets())
    parser.add_argument("--preset", default=None, metavar="NAME",
                        help=f"a named set of cell and expert settings (config/sim_preset/: {names}; "
                             "or a YAML path); --cell and --expert-* flags given too win over it")


def cell_items(preset: dict | None) -> list[str]:
    """A loaded preset's cell overrides as ``key=value`` items, the form ``--cell`` takes."""
    return _dotlist(preset["cell"]) if preset else []


def _dotlist(d: dict, prefix: str = "") -> list[str]:
    import json

    out = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += _dotlist(v, f"{prefix}{k}.")
        else:  # JSON is YAML: null, lists and numbers read back as they were
            out.append(f"{prefix}{k}={json.dumps(v)}")
    return out


def apply_preset(args: argparse.Namespace, fold_cell: bool = True) -> dict | None:
    """Fold ``args.preset`` into ``args``: its cell overrides go before ``args.cell`` (so a
    ``--cell`` flag overrides them; ``fold_cell=False`` leaves ``args.cell`` alone for a caller
    that places ``cell_items(preset)`` itself), its real cell overrides go before
    ``args.real_set`` where the command has one, and its expert settings fill the ``--expert-*``
    flags that were not given. Returns the loaded preset (None without ``--preset``)."""
    name = getattr(args, "preset", None)
    if not name:
        return None
    preset = load_preset(name)
    if fold_cell:
        args.cell = cell_items(preset) + list(getattr(args, "cell", []) or [])
    if hasattr(args, "real_set"):  # cycle_time.py --real-cell: --real-set flags win
        args.real_set = _dotlist(preset["real_cell"]) + list(args.real_set or [])
    for key, attr in EXPERT_KEYS.items():
        if key in preset["expert"] and getattr(args, attr, None) is None:
            value = preset["expert"][key]
            setattr(args, attr, "none" if value is None else value)  # null: the setting off
    return preset


def preset_settings(name: str) -> tuple[dict, dict]:
    """A preset as Python callers take it: its sim cell config (for ``make_sim_cell``) and its
    ``ScriptedExpert`` keywords, e.g. cell v2's settings on this cell::

        cell, expert = preset_settings("v2")
        sim = make_sim_cell(merge_cell(cell, {"exemplar": "chi_3", "cameras": []}))
        agent = ScriptedExpert(seed=4, **expert)
    """
    from diffusion_policy.control.scripted_expert import expert_kwargs

    args = argparse.Namespace(preset=name, **{attr: None for attr in EXPERT_KEYS.values()})
    preset = apply_preset(args, fold_cell=False)  # the expert flags, as a command fills them
    return dict(preset["cell"]), expert_kwargs(args)


def merge_cell(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``, the nested mappings (``rehang``, ``score``, ...) merged key by
    key, as ``--cell`` flags fold into a preset's cell."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge_cell(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out
