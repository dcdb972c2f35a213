"""Articulated chicken carcass for the simulated cell: exemplar specs (YAML), the MJCF body and the
seeded per-episode variation (pose, leg spread, pad-skin friction, mass).

A carcass lies breast-down; its legs point along local -x (towards the robot at yaw 0), the left
leg (grasped by the left jaw) at +y. Each leg is a thigh (hip: pitch + splay hinges) and a
drumstick (knee hinge) ending in a hock, modelled as a slight bulge the jaws clamp on and the
shackle slot catches. New birds are new YAML files in ``config/carcass/``: no code.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ...common.config import check_keys
from .mjcf import fmt

CARCASS_DIR_ENV = "CHICGRASP_CARCASS_DIR"
LEG_SIDES = ("left", "right")  # +y, -y in the carcass frame
SKIN_PRIORITY = 1  # below the pads (2), above the table (0)


def default_carcass_dir() -> Path:
    """The package's ``config/carcass`` (found in a wheel as in a checkout; override with
    $CHICGRASP_CARCASS_DIR)."""
    from diffusion_policy import CONFIG_DIR

    env = os.environ.get(CARCASS_DIR_ENV)
    if env:
        return Path(env)
    return CONFIG_DIR / "carcass"


@dataclass
class CarcassSpec:
    """One bird (an exemplar). Lengths in metres, masses in kg, angles in degrees in YAML."""

    name: str
    description: str = ""
    mass_kg: float = 2.0
    torso_half_size_m: tuple = (0.12, 0.085, 0.055)  # ellipsoid semi-axes x (along body), y, z
    leg_spacing_m: float = 0.14  # between the two hocks (grasp points)
    hip_spacing_m: float = 0.11
    thigh_length_m: float = 0.08
    thigh_radius_m: float = 0.026
    drumstick_length_m: float = 0.11
    drumstick_radius_m: float = 0.018
    shank_radius_m: float = 0.009
    hock_radius_m: float = 0.014
    leg_mass_fraction: float = 0.11  # each leg
    hip_stiffness_nm_rad: float = 10.0
    knee_stiffness_nm_rad: float = 10.0
    joint_damping: float = 0.5
    skin_table_friction: float = 0.35  # wet skin on the table
    pad_friction_range: tuple = (0.40, 0.60)  # pad-skin mu, drawn per episode
    colour_rgba: tuple = (0.93, 0.80, 0.68, 1.0)
    # per-episode randomization
    pos_range_m: tuple = (0.03, 0.03)  # +- x, y around the nominal position
    yaw_range_deg: float = 5.0
    leg_spread_range_m: float = 0.01  # +- change of the hock spacing
    mass_scale_range: tuple = (0.95, 1.05)

    @property
    def leg_mass_kg(self) -> float:
        return self.mass_kg * self.leg_mass_fraction

    @property
    def torso_mass_kg(self) -> float:
        return self.mass_kg * (1.0 - 2.0 * self.leg_mass_fraction)

    def validate(self, source: str) -> "CarcassSpec":
        if not 0.5 <= self.mass_kg <= 5.0:
            raise ValueError(f"{source}: mass_kg={self.mass_kg} is not a chicken (0.5-5 kg)")
        if self.hock_radius_m <= self.shank_radius_m:
            raise ValueError(f"{source}: hock_radius_m must exceed shank_radius_m")
        lo, hi = self.pad_friction_range
        if not 0 < lo <= hi:
            raise ValueError(f"{source}: pad_friction_range must be 0 < low <= high, got {self.pad_friction_range}")
        if abs(self.yaw_range_deg) > 15:
            raise ValueError(f"{source}: yaw_range_deg={self.yaw_range_deg}; a fixed top-down gripper takes "
                             "about +-5 deg, keep it <= 15")
        return self


_SPEC_FIELDS = {f.name for f in dataclasses.fields(CarcassSpec)}


def list_exemplars(carcass_dir: str | Path | None = None) -> list[str]:
    d = Path(carcass_dir) if carcass_dir else default_carcass_dir()
    return sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []


def load_exemplar(name_or_path: str, carcass_dir: str | Path | None = None,
                  overrides: dict[str, Any] | None = None) -> CarcassSpec:
    """Exemplar by name (``chi_1``) from the carcass directory, or by YAML path.

    Fails with one line naming the file/key and the valid choices.
    """
    d = Path(carcass_dir) if carcass_dir else default_carcass_dir()
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml"):
        path = p
        if not path.is_file():
            raise FileNotFoundError(f"carcass exemplar file {path} does not exist")
    else:
        path = d / f"{name_or_path}.yaml"
        if not path.is_file():
            raise ValueError(f"unknown carcass exemplar {name_or_path!r} (looked for {path}); valid: "
                             f"{', '.join(list_exemplars(d)) or '(none found)'}")
    with open(path) as f:
        raw = yaml.safe_load(f) or {}
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a mapping of carcass fields")
    raw = {**raw, **(overrides or {})}
    check_keys(raw, _SPEC_FIELDS, str(path))
    raw.setdefault("name", path.stem)
    for k, v in list(raw.items()):
        if isinstance(v, list):
            raw[k] = tuple(v)
    return CarcassSpec(**raw).validate(str(path))


# ----------------------------------------------------------------------------------------------
# Geometry
# ----------------------------------------------------------------------------------------------

def leg_geometry(spec: CarcassSpec, side: str) -> dict[str, np.ndarray]:
    """Carcass-frame points of one leg: hip, knee, hock (grasp point). z from the table plane."""
    s = 1.0 if side == "left" else -1.0
    ax, _, az = spec.torso_half_size_m
    hip = np.array([-0.75 * ax, s * spec.hip_spacing_m / 2, 0.6 * az])
    hock = np.array([hip[0] - spec.thigh_length_m * 0.9 - spec.drumstick_length_m,
                     s * spec.leg_spacing_m / 2, spec.hock_radius_m])
    # knee between, a little raised: the drumstick rests sloping down to the hock on the table
    knee_xy = hip[:2] + (hock[:2] - hip[:2]) * (spec.thigh_length_m * 0.9 /
                                                (spec.thigh_length_m * 0.9 + spec.drumstick_length_m))
    knee = np.array([knee_xy[0], knee_xy[1], max(spec.drumstick_radius_m, spec.thigh_radius_m) + 0.002])
    return {"hip": hip, "knee": knee, "hock": hock}


def carcass_mjcf(spec: CarcassSpec, name: str = "carcass") -> str:
    """``<body>`` with a free joint named ``{name}_root``; sites ``{name}_{side}_grasp`` mark the
    grasp points, ``{name}_{side}_hip`` the hips. Every geom carries a group (1: visible)."""
    ax, ay, az = spec.torso_half_size_m
    rgba = fmt(spec.colour_rgba)
    skin = (f'group="1" rgba="{rgba}" friction="{spec.skin_table_friction} 0.005 0.0001" '
            f'priority="{SKIN_PRIORITY}" condim="3" solref="0.004 1" solimp="0.92 0.97 0.002"')
    legs = []
    for side in LEG_SIDES:
        g = leg_geometry(spec, side)
        hip, knee, hock = g["hip"], g["knee"], g["hock"]
        k_rel = knee - hip
        h_rel = hock - knee
        shank_start = knee + 0.45 * (hock - knee)
        m_thigh, m_drum = 0.55 * spec.leg_mass_kg, 0.45 * spec.leg_mass_kg
        legs.append(f"""
      <body name="{name}_{side}_thigh" pos="{fmt(hip)}">
        <joint name="{name}_{side}_hip_pitch" type="hinge" axis="0 1 0" range="-0.6 2.2" limited="true"
               stiffness="{spec.hip_stiffness_nm_rad}" damping="{spec.joint_damping}" armature="0.002"/>
        <joint name="{name}_{side}_hip_splay" type="hinge" axis="0 0 1" range="-0.5 0.5" limited="true"
               stiffness="{spec.hip_stiffness_nm_rad}" damping="{spec.joint_damping}" armature="0.002"/>
        <site name="{name}_{side}_hip" size="0.005" group="3"/>
        <geom name="{name}_{side}_thigh" type="capsule" fromto="0 0 0 {fmt(k_rel)}"
              size="{spec.thigh_radius_m}" mass="{fmt(m_thigh)}" {skin}/>
        <body name="{name}_{side}_drumstick" pos="{fmt(k_rel)}">
          <joint name="{name}_{side}_knee" type="hinge" axis="0 1 0" range="-1.2 1.2" limited="true"
                 stiffness="{spec.knee_stiffness_nm_rad}" damping="{spec.joint_damping}" armature="0.002"/>
          <geom name="{name}_{side}_drumstick" type="capsule" fromto="0 0 0 {fmt(shank_start - knee)}"
                size="{spec.drumstick_radius_m}" mass="{fmt(0.75 * m_drum)}" {skin}/>
          <geom name="{name}_{side}_shank" type="capsule" fromto="{fmt(shank_start - knee)} {fmt(h_rel)}"
                size="{spec.shank_radius_m}" mass="{fmt(0.15 * m_drum)}" {skin}/>
          <geom name="{name}_{side}_hock" type="sphere" pos="{fmt(h_rel)}" size="{spec.hock_radius_m}"
                mass="{fmt(0.1 * m_drum)}" {skin}/>
          <site name="{name}_{side}_grasp" pos="{fmt(h_rel)}" size="0.004" rgba="0 1 0 1" group="3"/>
        </body>
      </body>""")
    return f"""
    <body name="{name}" pos="0 0 0">
      <freejoint name="{name}_root"/>
      <site name="{name}_centre" pos="0 0 {az}" size="0.005" group="3"/>
      <geom name="{name}_torso" type="ellipsoid" size="{fmt([ax, ay, az])}" pos="0 0 {fmt(az + 0.004)}"
            mass="{fmt(0.9 * spec.torso_mass_kg)}" {skin}/>
      <geom name="{name}_breast_patch" type="box" size="{fmt([0.6 * ax, 0.55 * ay, 0.004])}" pos="0 0 0.004"
            mass="{fmt(0.1 * spec.torso_mass_kg)}" {skin}/>
      {''.join(legs)}
    </body>"""


# ----------------------------------------------------------------------------------------------
# Per-episode variation
# ----------------------------------------------------------------------------------------------

@dataclass
class CarcassEpisode:
    """What was drawn for one episode (all JSON-able)."""

    offset_xy_m: tuple
    yaw_rad: float
    leg_spread_m: float  # change of the hock spacing (+ wider)
    pad_friction: float
    mass_scale: float

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


def sample_episode(spec: CarcassSpec, rng: np.random.Generator,
                   fixed: dict[str, Any] | None = None) -> CarcassEpisode:
    """Seeded draw; ``fixed`` pins any field (e.g. ``{"pad_friction": 0.1}`` for a slip test)."""
    px, py = spec.pos_range_m
    draw = dict(
        offset_xy_m=(float(rng.uniform(-px, px)), float(rng.uniform(-py, py))),
        yaw_rad=float(np.deg2rad(rng.uniform(-spec.yaw_range_deg, spec.yaw_range_deg))),
        leg_spread_m=float(rng.uniform(-spec.leg_spread_range_m, spec.leg_spread_range_m)),
        pad_friction=float(rng.uniform(*spec.pad_friction_range)),
        mass_scale=float(rng.uniform(*spec.mass_scale_range)),
    )
    for k, v in (fixed or {}).items():
        if k not in draw:
            raise ValueError(f"reset option carcass.{k} is not a per-episode variable; use one of {', '.join(draw)}")
        draw[k] = tuple(v) if isinstance(v, (list, tuple)) else float(v)
    return CarcassEpisode(**draw)
