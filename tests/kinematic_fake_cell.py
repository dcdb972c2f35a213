"""TEST FAKE: a kinematic stand-in for the simulated cell, implementing the Cell protocol only.

No physics: the TCP moves toward each target at a bounded speed, a jaw clamps the leg under it
when it closes within a tolerance, both legs clamped carry the bird, opening both jaws within
reach of the shackle hangs it. Images are flat colours with the legs and the TCP drawn in, so
image keys have the real shapes and dtypes. Used to exercise the runner, the demo writer and the
report quickly; the real robosuite cell is tested with the same code where it is fast enough.
"""
from __future__ import annotations

import numpy as np

from diffusion_policy.env.base import RGB_KEYS

HOME_M = np.array([0.55, 0.0, 0.45])
SHACKLE_M = np.array([0.35, -0.45, 0.75])
LEG_SPACING_M = 0.14
JAW_CLOSE_S = 0.15
CLAMP_TOL_M = 0.02
HANG_TOL_M = 0.03
MAX_SPEED_MPS = 0.6
EXEMPLARS = {"chi_1": 0.0, "chi_2": 0.01, "chi_3": -0.01}  # leg-spacing offset per exemplar


def make_fake_cell(cfg: dict | None = None) -> "KinematicFakeCell":
    """Factory with the same shape as ``make_sim_cell(cfg)``."""
    return KinematicFakeCell(**(cfg or {}))


class KinematicFakeCell:
    def __init__(self, exemplar: str = "chi_1", cameras=RGB_KEYS, image_hw=(96, 96),
                 n_obs_steps: int = 2, control_hz: float = 10.0, include_oracle: bool = True,
                 pick_timeout_s: float = 30.0):
        unknown = [c for c in cameras if c not in RGB_KEYS]
        if unknown:
            raise ValueError(f"fake cell: unknown camera(s) {unknown}")
        self.cameras = list(cameras)
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        self.exemplar = exemplar
        self.include_oracle = include_oracle
        self.n_obs_steps = int(n_obs_steps)
        self.control_dt_s = 1.0 / float(control_hz)
        self.pick_timeout_s = pick_timeout_s
        self.reset(seed=0, exemplar=exemplar)

    # ---------------------------------------------------------------- protocol
    def reset(self, seed=None, exemplar: str | None = None, **options):
        exemplar = exemplar or self.exemplar
        if exemplar not in EXEMPLARS:
            raise ValueError(f"fake cell: unknown exemplar {exemplar!r}; use one of "
                             f"{sorted(EXEMPLARS)}")
        rng = np.random.default_rng(seed)
        centre = np.array([0.8 + rng.uniform(-0.03, 0.03), rng.uniform(-0.04, 0.04), 0.02])
        half = 0.5 * (LEG_SPACING_M + EXEMPLARS[exemplar])
        self.legs = np.stack([centre + [0, half, 0], centre - [0, half, 0]])  # left, right
        self.eef = HOME_M.copy()
        self.jaw_cmd = np.zeros(2)
        self.jaw = np.zeros(2)
        self.clamped = np.zeros(2, dtype=bool)
        self.t = 0.0
        self.lifted = False
        self.hung = False
        self.dropped = False
        self._frames = []
        self._push_frame()
        return self.get_obs()

    def get_obs(self):
        frames = self._frames[-self.n_obs_steps:]
        while len(frames) < self.n_obs_steps:
            frames = [frames[0]] + frames
        return {k: np.stack([f[k] for f in frames]) for k in frames[0]}

    def exec_actions(self, actions, timestamps):
        for a, ts in zip(np.asarray(actions, float), np.asarray(timestamps, float)):
            while self.t + 1e-9 < ts:
                self._step(a)

    def wait_until(self, t_s):
        return None

    def now(self):
        return self.t

    def info(self):
        if self.hung:
            return dict(success=True, failure_reason=None)
        if self.t > self.pick_timeout_s and not self.clamped.any():
            reason = "timeout"
        elif self.clamped.sum() == 1:
            reason = "one_leg_only"
        elif not self.clamped.any():
            reason = "missed_leg"
        elif self.dropped:
            reason = "dropped_in_transfer"
        else:
            reason = "not_hung"
        return dict(success=False, failure_reason=reason, clamped=self.clamped.tolist())

    def render_frame(self, camera: str, hw=None):
        """Any camera at any size (videos); the fake draws the same top view for all."""
        keep = self.image_hw
        self.image_hw = tuple(hw or keep)
        try:
            return self._image(camera)
        finally:
            self.image_hw = keep

    # ---------------------------------------------------------------- kinematics
    def _step(self, action):
        dt = self.control_dt_s
        d = action[:3] - self.eef
        dist = float(np.linalg.norm(d))
        step = MAX_SPEED_MPS * dt
        self.eef = action[:3].copy() if dist <= step else self.eef + d * (step / dist)
        self.jaw_cmd = (action[3:5] > 0.5).astype(float)
        self.jaw += np.clip(self.jaw_cmd - self.jaw, -dt / JAW_CLOSE_S, dt / JAW_CLOSE_S)
        jaw_pos = np.stack([self.eef + [0, LEG_SPACING_M / 2, 0], self.eef - [0, LEG_SPACING_M / 2, 0]])
        for j in range(2):
            if self.jaw[j] >= 1.0 and not self.clamped[j] and not self.lifted:
                if np.linalg.norm(jaw_pos[j] - self.legs[j]) < CLAMP_TOL_M:
                    self.clamped[j] = True
            if self.jaw[j] < 0.5 and self.clamped[j]:
                self.clamped[j] = False
                if self.lifted:
                    if np.linalg.norm(self.eef - SHACKLE_M) < HANG_TOL_M:
                        self.hung = True
                    else:
                        self.dropped = True
        if self.clamped.all():
            self.legs = jaw_pos
            self.lifted = self.lifted or self.eef[2] > 0.07
        self.t += dt
        self._push_frame()

    def _joints(self):
        x, y, z = self.eef
        return np.array([np.arctan2(y, x), -1.0 + z, 1.5 - x, -1.57, -1.57, 0.0])

    def _image(self, key):
        h, w = self.image_hw
        img = np.full((h, w, 3), (180, 40, 40), dtype=np.uint8)  # red table
        for p, colour in ((self.legs[0], (230, 200, 170)), (self.legs[1], (230, 200, 170)),
                          (self.eef, (40, 40, 40))):
            u = int(np.clip((p[1] + 0.5) * w, 0, w - 1))
            v = int(np.clip((1.2 - p[0]) * h, 0, h - 1))
            img[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3] = colour
        if key == "eye_in_hand_rgb":
            img[:, :, 2] = np.uint8(255 * min(self.eef[2], 1.0))
        return img

    def _push_frame(self):
        f = {k: self._image(k) for k in self.cameras}
        f["robot_joint_pos"] = self._joints().astype(np.float32)
        f["robot_eef_pos"] = self.eef.astype(np.float32)
        f["jaw_state"] = np.round(self.jaw).astype(np.float32)
        if self.include_oracle:
            f["oracle_left_leg_pos"] = self.legs[0].astype(np.float32)
            f["oracle_right_leg_pos"] = self.legs[1].astype(np.float32)
            f["oracle_left_leg_from_tcp"] = (self.legs[0] - self.eef).astype(np.float32)
            f["oracle_right_leg_from_tcp"] = (self.legs[1] - self.eef).astype(np.float32)
        f["timestamp"] = np.float64(self.t)
        self._frames.append(f)
        del self._frames[:-self.n_obs_steps]


class FakeCellOracleAgent:
    """TEST FAKE agent for the kinematic fake cell: above the legs, down, right jaw, then left.

    ``miss_every``: every k-th episode (by reset count) aims 5 cm off, so some episodes fail.
    """

    def __init__(self, miss_every: int = 0):
        self.miss_every = int(miss_every)
        self.n_resets = 0

    def reset(self):
        self.n_resets += 1
        self.phase, self.closing = 0, 0

    def act(self, obs):
        legs = np.stack([obs["oracle_left_leg_pos"][-1], obs["oracle_right_leg_pos"][-1]])
        centre = legs.mean(0)
        if self.miss_every and self.n_resets % self.miss_every == 0:
            centre = centre + [0.05, 0.0, 0.0]
        eef = obs["robot_eef_pos"][-1]
        if self.phase == 0:
            target = centre + [0.0, 0.0, 0.15]
            if np.linalg.norm(eef - target) < 0.01:
                self.phase = 1
            return np.array([[*target, 0.0, 0.0]])
        if self.phase == 1:
            if np.linalg.norm(eef - centre) < 0.005:
                self.phase = 2
            return np.array([[*centre, 0.0, 0.0]])
        self.closing += 1
        return np.array([[*centre, float(self.closing > 2), 1.0]])  # right first, then left
