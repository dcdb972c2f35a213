"""The UR10e control loop in-process on the ur_rtde fake: the fixture and helpers the controller
tests share (the same ``ControlLoop`` the controller process runs, cycled by the test)."""
import itertools
import math
import time

import numpy as np
import pytest

from diffusion_policy.common.shm_ring import SharedRing
from diffusion_policy.env.real import fake_rtde
from diffusion_policy.env.real.ur10e_controller import (CMD_KEEPALIVE, STATE_SPECS, ControlLoop,
                                                        RobotConfig, make_backend)

START = (0.55, 0.0, 0.45)
_ids = itertools.count()


def _cmds(*rows):
    """A command batch as the queue returns it: rows of (code, pos, t)."""
    return {"cmd": np.array([r[0] for r in rows], np.int64),
            "pos": np.array([r[1] for r in rows], np.float64).reshape(-1, 3),
            "t": np.array([r[2] for r in rows], np.float64)}


NO_CMDS = _cmds()


@pytest.fixture
def loop_factory(tmp_path):
    """An in-process control loop on the fake ur_rtde robot (same code the process runs)."""
    made = []

    def make(**overrides):
        fake = dict(start_tcp_pose=(*START, math.pi, 0, 0), unlock_delay_s=0.2,
                    record_path=str(tmp_path / "calls.json"))
        fake.update(overrides.pop("fake", {}))
        overrides.setdefault("protective_stop_unlock_delay_s", 0.2)
        # the robot-side watchdog stops the script after 1/f s without a cycle: tests that do not
        # exercise it give it room for a slow CI machine
        overrides.setdefault("rtde_watchdog_hz", 2.0)
        cfg = RobotConfig(backend="fake_rtde", ip=f"fake-{next(_ids)}", fake=fake, **overrides)
        backend = make_backend(cfg)
        backend.connect()
        ring = SharedRing.create(STATE_SPECS, 2048)
        loop = ControlLoop(cfg, backend, ring)
        made.append((backend, ring))
        return loop, fake_rtde._ROBOTS[cfg.ip]

    yield make
    for backend, ring in made:
        backend.close()
        ring.close()


KEEPALIVE = _cmds((CMD_KEEPALIVE, [0, 0, 0], 0.0))


def run_cycles(loop, n, cmds=None, dt=0.004, keepalive=True):
    """``n`` control cycles; like the real cell, keep the watchdog fed unless told not to."""
    out = []
    idle = KEEPALIVE if keepalive else NO_CMDS
    for i in range(n):
        loop.cycle(cmds if (cmds is not None and i == 0) else idle)
        out.append(loop.limiter.pos.copy())
        time.sleep(dt)
    return np.array(out)


def servo_calls(robot):
    return [c for c in robot.calls if c[0] == "servoL"]


