"""Scripted pick-phase expert for the simulated cell: a ``PickAgent`` that reads the ``oracle_``
leg keypoints and moves like the paper's teleoperators.

``expert`` style: approach above the legs, descend to the hocks with the RIGHT jaw aligned on the
right leg, close it, shift to align the LEFT jaw on the left leg, close it (staggered), hold.
Seeded human-like variation per episode: speed, approach height and path bow, pauses, reaction
delay, alignment tolerance, small target corrections. Failure styles for the realism figures
(physics decides what becomes of them): ``naive`` (both jaws at once at a fixed height from the
first view), ``too_low`` (the paper's observed failure: the grasp lands below the ideal point on
the leg, i.e. ``too_low_m`` from the hock towards the body, on the thick drumstick the shackle slot
cannot take), ``early_close`` (both jaws closed before reaching the legs), ``one_leg`` (only one
jaw over a leg), ``collide`` (a careless descent onto the breast instead of the legs: the gripper
presses on the bird). Usage::

    from diffusion_policy.control.scripted_expert import ScriptedExpert
    agent = ScriptedExpert(style="expert", seed=4)      # act(obs) -> (1, 5) jaw bits 0/1
    HybridController(cell).run_episode(agent, seed=4)
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from ..action import ACTION_DIM

STYLES = ("expert", "naive", "too_low", "early_close", "one_leg", "collide")
JAW_HALF_SPACING_M = 0.07  # jaw centres at TCP y +- this
PAD_HALF_HEIGHT_M = 0.016  # the pads reach this far below the TCP (env/sim/dual_jaw_gripper.py)


@dataclass
class ExpertParams:
    """One episode's operator: the first block is drawn from the seed (``OPERATOR_RANGES``), the
    rest is the procedure every operator follows (fixed; named so the dataset's definition reads
    here rather than in numbers inside ``act``)."""

    speed_mps: float
    descend_speed_mps: float
    approach_z_m: float
    bow_m: float  # sideways bow of the approach path
    pause_prob: float
    reaction_steps: int  # steps between alignment and the valve command
    align_tol_m: float
    jitter_m: float  # size of the small corrections
    grasp_dz_m: float  # above the hock centre
    # the procedure
    above_reached_m: float = 0.01  # the approach ends once the TCP is this close above the legs
    pause_steps: tuple = (1, 4)  # a hesitation lasts [lo, hi) control steps
    align_slack_m: float = 0.002  # aligned: within align_tol_m plus this of the first jaw's spot
    early_close_frac: float = 0.3  # early_close: valves fire 30 % of the way down
    vent_steps: int = 1  # after the right valve, extra steps before the shift (it vents)
    shift_fraction: float = 0.5  # the left jaw's offset is split: the fingers centre the rest
    shift_max_m: float = 0.012
    shift_speed_frac: float = 0.3  # of speed_mps: the held right leg is not dragged
    shift_reach_m: float = 0.003
    shift_max_steps: int = 12
    jitter_z_frac: float = 0.3  # corrections are mostly sideways
    # touchdown: the last ``touchdown_m`` of the descent at most ``touchdown_speed_mps``, so a fast
    # operator still sets the pads down gently (at the hocks the pads are ~2 mm above the table;
    # a pad arriving at 0.2-0.36 m/s presses on it harder than the judge's collision force).
    # None: no cap (cell v2's demos, whose descents are 0.05-0.09 m/s anyway)
    touchdown_m: float = 0.015
    touchdown_speed_mps: float | None = None
    # pad clearance: the TCP never aims lower than the pads' lower edges this far above the table
    # (z = 0). A hock lies ~13-20 mm up and the pads reach 16 mm below the TCP, so a grasp centred
    # on a low hock presses the pads on the table: a compliant servo rests them there, a stiff
    # one (the real arm's; osc_kp=1000) pushes harder than the judge's collision force.
    # None: no floor (cell v2's demos)
    pad_clearance_m: float | None = None
    # pace: how the phases join (PACES). "operator" (cell v2's demos) waits out each step: the TCP
    # settles above the legs, then on them, before the reaction starts, and the left valve has its
    # own reaction after the shift. "flowing" joins them as a practised operator does: the
    # reaction runs while the arm settles on the leg (a valve still fires only with its jaw
    # aligned), the shift starts with the right valve, the left valve fires as the shift arrives.
    # "brisk" is "flowing" whose descent also starts as the approach's target arrives above the
    # spot, while the arm is still on its way (tried before the touchdown cap existed, the pads then
    # hit the table: use it with touchdown_speed_mps)
    react_while_settling: bool = False
    descend_while_settling: bool = False
    shift_reaction: bool = True  # a reaction between the right valve and the shift
    second_reaction: bool = True  # a reaction between the shift's arrival and the left valve
    # grasp height (GRASP_HEIGHTS): both jaws close at one height, the TCP's, and the two hocks
    # may lie up to ~1 cm apart in height. "higher_hock" (cell v2's demos) centres the pads on the
    # higher hock, so the lower one is clamped above its centre by the difference: once the bird
    # hangs, its weight pulls that hock's bulge down out of the pads, and at the timed rehang's
    # speeds it leaves them. "lower_hock" centres them on the lower one, so the higher hock is
    # clamped below its centre and its bulge sits on the pads like a stop (docs/grip_physics.md).
    grasp_height: str = "higher_hock"


# procedure fields per pace (everything else in ExpertParams is the same for both)
PACES = {"operator": {},
         "flowing": dict(react_while_settling=True, vent_steps=0,
                         shift_reaction=False, second_reaction=False)}
PACES["brisk"] = dict(PACES["flowing"], descend_while_settling=True)
# the TCP's grasp height from the two hocks' heights (before ExpertParams.grasp_dz_m)
GRASP_HEIGHTS = {"higher_hock": max, "lower_hock": min}

# Cell v3's expert, matched to its stiff servo and timed rehang (env/sim/cell.py): 4x the drawn
# operators' speeds, phases joined without waits, the pads centred on the lower hock, set down
# at 0.1 m/s over the descent's last 15 mm and kept 2 mm off the table. Cell v2's demos: 1x,
# "operator", "higher_hock", no touchdown cap, no floor (config/sim_preset/v2.yaml).
DEFAULTS = dict(speed_scale=4.0, pace="brisk", grasp_height="lower_hock",
                touchdown_speed_mps=0.1, pad_clearance_m=0.002)


# the operator's draw per episode: (low, high) of uniform draws, integers for reaction_steps
OPERATOR_RANGES = dict(speed_mps=(0.10, 0.18), descend_speed_mps=(0.05, 0.09),
                       approach_z_m=(0.09, 0.14), bow_m=(-0.04, 0.04), pause_prob=(0.0, 0.06),
                       reaction_steps=(1, 4), align_tol_m=(0.003, 0.006),
                       jitter_m=(0.0, 0.0015), grasp_dz_m=(0.0015, 0.004))


def draw_operator(rng: np.random.Generator, speed_scale: float = DEFAULTS["speed_scale"],
                  pace: str = DEFAULTS["pace"], grasp_height: str = DEFAULTS["grasp_height"],
                  touchdown_speed_mps: float | None = DEFAULTS["touchdown_speed_mps"],
                  pad_clearance_m: float | None = DEFAULTS["pad_clearance_m"]) -> ExpertParams:
    """One operator from ``OPERATOR_RANGES`` (the draw order is the dataset's: do not reorder);
    ``speed_scale`` scales both speeds after the draw, ``pace`` sets how the phases join
    (``PACES``), ``grasp_height`` where the jaws close (``GRASP_HEIGHTS``) and
    ``touchdown_speed_mps`` caps the descent's last ``touchdown_m`` and ``pad_clearance_m`` keeps
    the pads off the table, so the same seed is the same operator."""
    drawn = {}
    for name, (lo, hi) in OPERATOR_RANGES.items():
        drawn[name] = int(rng.integers(lo, hi)) if name == "reaction_steps" else float(
            rng.uniform(lo, hi))
    drawn["speed_mps"] *= speed_scale
    drawn["descend_speed_mps"] *= speed_scale
    return ExpertParams(**drawn, **PACES[pace], grasp_height=grasp_height,
                        touchdown_speed_mps=touchdown_speed_mps, pad_clearance_m=pad_clearance_m)


def _float_or_none(text: str):
    """A flag's number, or ``none`` (the setting off: no cap, no floor)."""
    if str(text).lower() in ("none", "null"):
        return "none"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'none', got {text!r}") from None


def add_expert_args(parser) -> None:
    """The command-line flags that choose the expert's speed, pace, grasp height, touchdown speed
    and pad clearance (``--expert-speed``, ``--expert-pace``, ``--expert-grasp-height``,
    ``--expert-touchdown-speed``, ``--expert-pad-clearance``), as the demo generator and the
    cycle-time benchmarks take them (``--preset`` may fill them: ``env/sim/presets.py``). Each
    defaults to cell v3's expert (``DEFAULTS``); ``--preset v2`` gives cell v2's."""
    d = DEFAULTS
    parser.add_argument("--expert-speed", type=float, default=None,
                        help="the scripted expert's speed_scale (its operators' speeds times this; "
                             f"default {d['speed_scale']:g}; cell v2's demos: 1)")
    parser.add_argument("--expert-pace", choices=sorted(PACES), default=None,
                        help=f"how the scripted expert joins its phases (default {d['pace']}: it "
                             "reacts while the arm settles, fires the two valves without waits "
                             "between them and descends while the arm is still arriving above the "
                             "legs; flowing: the same but it waits above the legs; operator: "
                             "cell v2's demos, with an operator's waits)")
    parser.add_argument("--expert-grasp-height", choices=sorted(GRASP_HEIGHTS), default=None,
                        help=f"where the expert's jaws close (default {d['grasp_height']}: at the "
                             "lower hock, so neither hock is clamped above its centre; "
                             "higher_hock: cell v2's demos)")
    parser.add_argument("--expert-touchdown-speed", type=_float_or_none, default=None, metavar="M_S",
                        help="cap the expert's descent to this speed over its last 15 mm (default "
                             f"{d['touchdown_speed_mps']:g}, so the fast descent does not strike the "
                             "table; none: no cap, as in cell v2's demos)")
    parser.add_argument("--expert-pad-clearance", type=_float_or_none, default=None, metavar="M",
                        help="never aim the TCP so low that the pads' lower edges come within M of "
                             f"the table (default {d['pad_clearance_m']:g}, as the stiff servo "
                             "needs; none: no floor, as in cell v2's demos)")


def expert_kwargs(args) -> dict:
    """``ScriptedExpert`` keywords from those flags: only the ones given (empty: the expert's
    defaults, cell v3's); ``none`` turns the touchdown cap or the pad floor off."""
    out = {}
    if args.expert_speed is not None:
        if not args.expert_speed > 0:
            raise SystemExit(f"error: --expert-speed must be positive, got {args.expert_speed}")
        out["speed_scale"] = float(args.expert_speed)
    if args.expert_pace:
        out["pace"] = args.expert_pace
    if args.expert_grasp_height:
        out["grasp_height"] = args.expert_grasp_height
    for attr, key, flag, ok, rule in (
            ("expert_touchdown_speed", "touchdown_speed_mps", "--expert-touchdown-speed",
             lambda v: v > 0, "positive"),
            ("expert_pad_clearance", "pad_clearance_m", "--expert-pad-clearance",
             lambda v: v >= 0, ">= 0")):
        value = getattr(args, attr, None)
        if value is None:
            continue
        if value == "none":
            out[key] = None
            continue
        if not ok(value):
            raise SystemExit(f"error: {flag} must be {rule} (or none), got {value}")
        out[key] = float(value)
    return out


def expert_settings(args) -> dict:
    """Every setting the expert runs with under those flags (``DEFAULTS`` under the given ones),
    as results files record them."""
    return {**DEFAULTS, **expert_kwargs(args)}


@dataclass
class _Geometry:
    """Where the jaws must go this step, from the leg points seen now."""

    left: np.ndarray
    right: np.ndarray
    grasp_z: float
    left_aligned: np.ndarray  # TCP with the left jaw on the left leg
    first: np.ndarray  # the first jaw's spot (the right jaw's, for the expert)
    above: np.ndarray  # over ``first`` at the approach height


class ScriptedExpert:
    def __init__(self, style: str = "expert", seed: int | None = None, control_dt_s: float = 0.1,
                 jaw_half_spacing_m: float = JAW_HALF_SPACING_M, too_low_m: float = 0.035,
                 naive_height_m: float = 0.03, grasp_offset_m=(0.0, 0.0, 0.0),
                 speed_scale: float = DEFAULTS["speed_scale"], pace: str = DEFAULTS["pace"],
                 grasp_height: str = DEFAULTS["grasp_height"],
                 touchdown_speed_mps: float | None = DEFAULTS["touchdown_speed_mps"],
                 pad_clearance_m: float | None = DEFAULTS["pad_clearance_m"]):
        if style not in STYLES:
            raise ValueError(f"unknown scripted expert style {style!r}; use one of {', '.join(STYLES)}")
        if not speed_scale > 0:
            raise ValueError(f"scripted expert speed_scale={speed_scale}: must be positive")
        if pace not in PACES:
            raise ValueError(f"scripted expert pace={pace!r}: use one of {', '.join(PACES)}")
        if grasp_height not in GRASP_HEIGHTS:
            raise ValueError(f"scripted expert grasp_height={grasp_height!r}: use one of "
                             f"{', '.join(GRASP_HEIGHTS)}")
        if touchdown_speed_mps is not None and not touchdown_speed_mps > 0:
            raise ValueError(f"scripted expert touchdown_speed_mps={touchdown_speed_mps}: must be "
                             "positive (or None: no cap)")
        if pad_clearance_m is not None and not pad_clearance_m >= 0:
            raise ValueError(f"scripted expert pad_clearance_m={pad_clearance_m}: must be >= 0 "
                             "(or None: no floor)")
        self.pace = pace
        self.grasp_height = grasp_height
        self.touchdown_speed_mps = None if touchdown_speed_mps is None else float(touchdown_speed_mps)
        self.pad_clearance_m = None if pad_clearance_m is None else float(pad_clearance_m)
        self.style = style
        self.seed = seed
        self.dt = float(control_dt_s)
        self.jaw_half = float(jaw_half_spacing_m)
        self.too_low_m = float(too_low_m)
        self.naive_height_m = float(naive_height_m)
        self.grasp_offset_m = np.asarray(grasp_offset_m, dtype=np.float64).reshape(3)
        self.speed_scale = float(speed_scale)
        self._episode = 0
        self.reset()

    def reset(self) -> None:
        # a fresh operator mood per episode, reproducible from (seed, episode count)
        self.rng = np.random.default_rng(None if self.seed is None else [self.seed, self._episode])
        self._episode += 1
        self.p = draw_operator(self.rng, self.speed_scale, self.pace, self.grasp_height,
                               self.touchdown_speed_mps, self.pad_clearance_m)
        self.phase = "approach"
        self.target = None
        self.jaws = np.zeros(2)
        self.wait = 0
        self.pause = 0
        self.start = None
        self.first_view = None
        self.progress = 0.0
        self.shift_goal = None

    # ------------------------------------------------------------------------------------------
    def act(self, obs: dict) -> np.ndarray:
        """One control step: hesitate, or carry on with the current phase; (1, 5) target + jaws."""
        eef = np.asarray(obs["robot_eef_pos"], dtype=np.float64).reshape(-1, 3)[-1]
        geo = self._geometry(obs, eef)
        if self.pause > 0:  # the operator hesitates: hold the target
            self.pause -= 1
            return self._out()
        if self.phase in ("approach", "descend") and self.rng.random() < self.p.pause_prob:
            self.pause = int(self.rng.integers(*self.p.pause_steps))
            return self._out()
        step = getattr(self, f"_{self.phase}", None)
        if step is not None:  # "hold": keep the last target, jaws closed: the detector takes over
            step(geo, eef)
        return self._out()

    def _geometry(self, obs: dict, eef: np.ndarray) -> _Geometry:
        # the true points where the cell also gives a detector's (perception: perceived): the
        # expert stands for an operator who sees the bird, the policy learns from what it perceives
        left = np.asarray(obs.get("true_left_leg_pos", obs["oracle_left_leg_pos"]),
                          dtype=np.float64).reshape(-1, 3)[-1]
        right = np.asarray(obs.get("true_right_leg_pos", obs["oracle_right_leg_pos"]),
                           dtype=np.float64).reshape(-1, 3)[-1]
        if self.target is None:
            self.target = eef.copy()
            self.start = eef.copy()
            self.first_view = (left.copy(), right.copy())
        if self.style == "naive":  # the first view only, both jaws together, fixed height
            left, right = self.first_view
        grasp_z = GRASP_HEIGHTS[self.p.grasp_height](left[2], right[2]) + self.p.grasp_dz_m
        if self.p.pad_clearance_m is not None:
            grasp_z = max(grasp_z, PAD_HALF_HEIGHT_M + self.p.pad_clearance_m)
        if self.style == "too_low":  # along the legs, towards the body (legs point along -x)
            heading = self._heading(obs)
            left = left + self.too_low_m * heading
            right = right + self.too_low_m * heading
        elif self.style == "naive":
            grasp_z = self.naive_height_m
        if self.grasp_offset_m.any():  # a deliberately imperfect grasp, in the carcass's frame
            heading = self._heading(obs)
            lateral = np.array([-heading[1], heading[0], 0.0])
            shift = self.grasp_offset_m[0] * heading + self.grasp_offset_m[1] * lateral
            left, right = left + shift, right + shift
            grasp_z += self.grasp_offset_m[2]
        # where the TCP must be for the right jaw on the right leg / the left jaw on the left leg
        right_aligned = np.array([right[0], right[1] + self.jaw_half, grasp_z])
        left_aligned = np.array([left[0], left[1] - self.jaw_half, grasp_z])
        both = 0.5 * (right_aligned + left_aligned)
        if self.style == "one_leg":  # left jaw over the right leg: the other jaw closes on air
            right_aligned = left_aligned = both = np.array([right[0], right[1] - self.jaw_half,
                                                            grasp_z])
        first = both if self.style in ("naive", "early_close", "one_leg") else right_aligned
        if self.style == "collide":  # down onto the breast, below where the legs are grasped
            torso = np.asarray(obs["oracle_carcass_pos"], dtype=np.float64).reshape(-1, 3)[-1]
            first = np.array([torso[0], torso[1], 0.005])
        above = np.array([first[0], first[1], self.p.approach_z_m])
        return _Geometry(left, right, grasp_z, left_aligned, first, above)

    # ------------------------------------------------------------------ the phases, in order
    def _approach(self, geo: _Geometry, eef: np.ndarray) -> None:
        """A smooth, slightly bowed path to above the first jaw's spot."""
        self.progress = min(1.0, self.progress + self.p.speed_mps * self.dt /
                            max(1e-6, np.linalg.norm(geo.above - self.start)))
        s = self.progress
        goal = self.start + (geo.above - self.start) * (3 * s * s - 2 * s ** 3)  # smooth start/stop
        goal[1] += self.p.bow_m * np.sin(np.pi * s)  # hand paths bow a little
        self._move_to(goal, 1.0)
        where = self.target if self.p.descend_while_settling else eef
        if s >= 1.0 and np.linalg.norm(where - geo.above) < self.p.above_reached_m:
            self.phase = "descend"

    def _descend(self, geo: _Geometry, eef: np.ndarray) -> None:
        """Down onto the first jaw's spot, correcting a little on the way."""
        goal = geo.first.copy()
        if self.style == "early_close":
            goal[2] = geo.grasp_z
            if eef[2] < self.p.approach_z_m - self.p.early_close_frac * (
                    self.p.approach_z_m - geo.grasp_z):
                self.jaws[:] = 1.0  # impatient: both valves while still well above the legs
                self.phase = "hold"
        speed = self.p.descend_speed_mps
        if (self.p.touchdown_speed_mps is not None
                and self.target[2] - goal[2] <= self.p.touchdown_m + 1e-9):
            speed = min(speed, self.p.touchdown_speed_mps)
        self._move_to(goal + self._jitter(), speed / self.p.speed_mps)
        # operator: the reaction starts once the TCP is on the spot; flowing: once the commanded
        # target is (the arm is still settling while the operator reacts)
        where = self.target if self.p.react_while_settling else eef
        if self.phase == "descend" and np.linalg.norm(where - geo.first) < (
                self.p.align_tol_m + self.p.align_slack_m):
            self.phase = "close_first"
            self.wait = self.p.reaction_steps

    def _close_first(self, geo: _Geometry, eef: np.ndarray) -> None:
        """React, then the right valve (both for the single-shot styles)."""
        self._move_to(geo.first, 1.0)
        if self.wait > 0:
            self.wait -= 1
        elif self.p.react_while_settling and np.linalg.norm(eef - geo.first) >= (
                self.p.align_tol_m + self.p.align_slack_m):
            pass  # reacted, but the jaw is not over the leg yet: the valve waits for the arm
        elif self.style in ("naive", "one_leg"):
            self.jaws[:] = 1.0
            self.phase = "hold"
        else:
            self.jaws[1] = 1.0  # right jaw first, as the paper's operators did
            self.phase = "shift"
            self.wait = self.p.reaction_steps * self.p.shift_reaction + self.p.vent_steps

    def _shift(self, geo: _Geometry, eef: np.ndarray) -> None:
        """Let the right valve vent, then move part of the way toward the left jaw's spot."""
        if self.wait > 0:
            self.wait -= 1
            self._move_to(self.target, 1.0)
            if self.wait == 0:
                self._plan_shift(geo, eef)
            return
        if self.shift_goal is None:  # flowing: the shift starts with the right valve
            self._plan_shift(geo, eef)
        self.shift_steps += 1
        self._move_to(self.shift_goal + self._jitter(), self.p.shift_speed_frac)
        if (np.linalg.norm(eef[:2] - self.shift_goal[:2]) < self.p.shift_reach_m
                or self.shift_steps > self.p.shift_max_steps):
            self.phase = "close_second"
            self.wait = self.p.reaction_steps if self.p.second_reaction else 0

    def _plan_shift(self, geo: _Geometry, eef: np.ndarray) -> None:
        # the right leg is held now, so dragging it fully would drag the whole bird: like the
        # operators, split the left jaw's offset and let its fingers centre the leg
        err_y = geo.left[1] - (eef[1] + self.jaw_half)
        dy = np.clip(self.p.shift_fraction * err_y, -self.p.shift_max_m, self.p.shift_max_m)
        self.shift_goal = self.target + np.array([0.0, dy, 0.0])
        self.shift_steps = 0

    def _close_second(self, geo: _Geometry, eef: np.ndarray) -> None:
        """React, then the left valve: both jaws closed, the stable-grasp detector takes over."""
        self._move_to(self.shift_goal, self.p.shift_speed_frac)
        if self.wait > 0:
            self.wait -= 1
        else:
            self.jaws[0] = 1.0
            self.phase = "hold"

    # ------------------------------------------------------------------------------------------
    @staticmethod
    def _heading(obs) -> np.ndarray:
        """Unit vector from the hocks towards the body (the carcass frame's +x, in the base frame)."""
        q = np.asarray(obs.get("oracle_carcass_quat", [[1, 0, 0, 0]]), dtype=np.float64).reshape(-1, 4)[-1]
        w, x, y, z = q / np.linalg.norm(q)
        return np.array([1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 0.0])

    def _jitter(self) -> np.ndarray:
        j = self.rng.normal(0.0, self.p.jitter_m, 3)
        j[2] *= self.p.jitter_z_frac
        return j

    def _move_to(self, goal: np.ndarray, speed_scale: float):
        step = self.p.speed_mps * speed_scale * self.dt
        d = goal - self.target
        n = float(np.linalg.norm(d))
        self.target = goal.copy() if n <= step else self.target + d * (step / n)

    def _out(self) -> np.ndarray:
        a = np.zeros((1, ACTION_DIM))
        a[0, :3] = self.target
        a[0, 3:] = self.jaws
        return a
