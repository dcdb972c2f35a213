"""The simulated cell's success judge: one pure function from per-step physics features to
``(success, failure_reason)``, every threshold in one ``ScoreConfig``.

The cell records one ``StepFeatures`` per control step (what the contacts and sites say happened:
which legs are clamped, how high the hocks are, where each hock sits in its jaw, collisions,
whether the bird rests on the shackle) and calls ``judge`` for ``info()``; tests call it on
hand-written feature sequences. Nothing here reads MuJoCo.

Reasons, checked in this order (the first that applies is the episode's reason):

- ``unstable_physics``: the simulation diverged (NaN, exploding speeds, the bird left the cell).
- ``collision``: an arm link, the gripper body or the camera holder hit the table, the shackle or
  the carcass (fingers pressing into the table count too) harder than ``collision_force_n``.
- ``missed_leg``: no leg was ever clamped between both fingers of a closed jaw.
- ``one_leg_only``: only one leg was ever clamped, or only one was clamped when the bird left the table.
- ``slip_during_lift``: both legs clamped, but the lift to ``lift_success_m`` was never reached with
  both held, or a hock moved more than ``slip_tolerance_m`` in its jaw on the way there.
- ``grasp_too_low``: lifted, but a jaw held its leg more than ``grasp_too_low_m`` up the leg from
  the hock (towards the body), and the bird was then lost or not hung (too low to rehang).
- ``dropped_in_transfer``: lifted, then a hock left its jaw (``lost_distance_m``) before release.
- ``not_hung``: released, but the bird does not rest on the shackle with both hocks in their slots.
- ``timeout`` (``env.base.final_reason``, applied by the controller): the pick phase ran out of time
  before a stable grasp was detected (unless the physics blew up or the arm collided first).

Usage::

    from diffusion_policy.env.sim.judge import ScoreConfig, StepFeatures, judge
    verdict = judge(steps, ScoreConfig())        # verdict.success, verdict.reason, verdict.summary
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ...common.config import dataclass_from_dict
from ..base import final_reason  # noqa: F401  (the controller's timeout rule, re-exported)

LEGS = ("left", "right")
SIM_REASONS = ("unstable_physics", "collision", "missed_leg", "one_leg_only", "slip_during_lift",
               "grasp_too_low", "dropped_in_transfer", "not_hung", "timeout")


@dataclass
class ScoreConfig:
    """Every threshold of the judge (plain values: YAML/Hydra friendly, ``cell.score`` in config)."""

    lift_success_m: float = 0.05  # both hocks this far above their rest height = lifted
    liftoff_m: float = 0.01  # the bird leaves the table: which legs are clamped then
    slip_tolerance_m: float = 0.015  # hock displacement in its jaw allowed on the way to the lift
    lost_distance_m: float = 0.04  # hock this far from its jaw centre = the leg left the jaw
    grasp_too_low_m: float = 0.02  # clamp point this far up the leg from the hock = too low
    collision_force_n: float = 30.0  # normal force of a forbidden contact that counts as a collision

    @classmethod
    def from_dict(cls, cfg: "dict | ScoreConfig | None") -> "ScoreConfig":
        if isinstance(cfg, ScoreConfig):
            return cfg
        out = dataclass_from_dict(cls, cfg or {}, "sim cell config key 'score'")
        for f in dataclasses.fields(cls):
            v = getattr(out, f.name)
            if not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"sim cell config key 'score.{f.name}' must be a positive number, got {v!r}")
        return out


@dataclass
class StepFeatures:
    """What physically happened at one control step (cell time ``t``)."""

    t: float
    commanded: tuple = (False, False)  # jaw commands (g_L, g_R) in force over this step
    clamped: dict = field(default_factory=dict)  # leg -> jaw holding it between both fingers
    lift_m: dict = field(default_factory=dict)  # leg -> hock height above its rest height
    hock_in_jaw: dict = field(default_factory=dict)  # clamped leg -> hock position in its jaw frame (3,)
    hock_to_jaw_m: dict = field(default_factory=dict)  # leg -> distance from its own jaw's centre
    grasp_offset_m: dict = field(default_factory=dict)  # clamped leg -> clamp point up the leg from the hock
    tilt_deg: float = 0.0  # tool axis off vertical
    collision: str | None = None  # what hit what, when a forbidden contact exceeded the threshold
    hang_ok: bool = False  # the bird rests on the shackle, both hocks in their slots, nothing else holds it
    unstable: str | None = None  # why the physics is not trusted any more


@dataclass
class Verdict:
    success: bool
    reason: str | None
    summary: dict  # the derived episode facts (JSON-able): max_legs_clamped, max_lift_m, slip_m, ...


def worse_pads_above_hock_mm(pads_above_hock_m: dict | None) -> float | None:
    """The summary's ``pads_above_hock_m`` reduced to its worse-held leg, in mm (None unless both
    legs were clamped): how far above its hock's centre the pads closed on that leg."""
    pads = pads_above_hock_m or {}
    return 1000.0 * max(pads.values()) if len(pads) >= 2 else None


def judge(steps: Sequence[StepFeatures], cfg: ScoreConfig | None = None) -> Verdict:
    """The episode's verdict from its per-step features (pure: same input, same output)."""
    cfg = cfg or ScoreConfig()
    max_clamped = 0
    clamp_time = liftoff = lift_time = release_time = lost_time = None
    max_lift = slip = tilt = 0.0
    slipped = lost = False
    refs: dict[str, np.ndarray] = {}
    offsets: dict[str, float] = {}
    pads_above: dict[str, float] = {}
    collision = unstable = None
    last = None
    for s in steps:
        last = s
        if unstable is None and s.unstable:
            unstable = s.unstable
        if unstable is not None:
            break  # nothing after a blow-up is physics
        if collision is None and s.collision:
            collision = (s.t, s.collision)
        n = len(s.clamped)
        max_clamped = max(max_clamped, n)
        if n == 2 and clamp_time is None:
            clamp_time = s.t
            # the tool's z points down: a hock below its jaw's centre is clamped above its own
            pads_above = {leg: float(np.asarray(rel, dtype=np.float64)[2])
                          for leg, rel in s.hock_in_jaw.items()}
        lifted, released = lift_time is not None, release_time is not None
        if not lifted:  # slip: hock displacement in its jaw since it was clamped, up to the lift
            for leg in list(refs):
                if leg not in s.clamped:
                    refs.pop(leg)
            for leg, rel in s.hock_in_jaw.items():
                rel = np.asarray(rel, dtype=np.float64)
                ref = refs.setdefault(leg, rel)
                slip = max(slip, float(np.linalg.norm(rel - ref)))
        lift = min(s.lift_m.get(leg, 0.0) for leg in LEGS)
        if liftoff is None and lift > cfg.liftoff_m and not released:
            liftoff = tuple(sorted(s.clamped))
        if n == 2 and not released:
            max_lift = max(max_lift, min(s.lift_m.get(leg, 0.0) for leg in s.clamped))
            for leg, off in s.grasp_offset_m.items():
                if not lifted:  # where the jaws held the legs as the bird went up
                    offsets[leg] = float(off)
        if n == 2 and not lifted and not released and lift >= cfg.lift_success_m:
            lift_time, lifted = s.t, True
            slipped = slip > cfg.slip_tolerance_m
        if lifted and not released:
            tilt = max(tilt, float(s.tilt_deg))
            if not all(s.commanded):
                release_time = s.t
            elif not lost and any(s.hock_to_jaw_m.get(leg, 0.0) > cfg.lost_distance_m for leg in LEGS):
                lost, lost_time = True, s.t
    hung = bool(release_time is not None and last is not None and last.hang_ok and unstable is None)
    too_low = [leg for leg, off in offsets.items() if off > cfg.grasp_too_low_m]

    if unstable is not None:
        reason = "unstable_physics"
    elif collision is not None:
        reason = "collision"
    elif max_clamped == 0:
        reason = "missed_leg"
    elif max_clamped == 1 or (liftoff is not None and len(liftoff) == 1):
        reason = "one_leg_only"
    elif lift_time is None or slipped:
        reason = "slip_during_lift"
    elif too_low and (lost or not hung):
        reason = "grasp_too_low"
    elif lost:
        reason = "dropped_in_transfer"
    elif not hung:
        reason = "not_hung"
    else:
        reason = None
    summary = dict(
        max_legs_clamped=max_clamped, clamp_time_s=clamp_time, legs_clamped_at_liftoff=list(liftoff or []),
        max_lift_m=max_lift, lift_time_s=lift_time, slip_m=slip, max_tool_tilt_deg=tilt,
        grasp_offset_m=offsets, pads_above_hock_m=pads_above,
        released=release_time is not None, release_time_s=release_time,
        lost_time_s=lost_time, hung=hung, collision=None if collision is None else collision[1],
        collision_time_s=None if collision is None else collision[0], unstable_detail=unstable or "")
    return Verdict(success=reason is None, reason=reason, summary=summary)
