"""First contact with a UR10e, on the ur_rtde fake that behaves like one: one test per defect a
first session on the real arm would have met (wrist snap, box jump, TCP and payload lost after a
recovery, silent loss of control, stop-and-go chunks, commands lost between threads, log floods)."""
import logging
import math
import sys
import threading
import time

import numpy as np
import pytest

from diffusion_policy.control.hybrid import HybridConfig, HybridController
from diffusion_policy.env.real import fake_rtde
from diffusion_policy.env.real.pose import pose_inv, pose_trans, rotation_angle_between
from diffusion_policy.env.real.ur10e_controller import (
    CMD_HOME, CMD_RECOVER, CMD_SCHEDULE, FAULT_BIT, HOME_ORIENTATION, HOME_OUTSIDE_BOX,
    STATUS_FAULT, STATUS_HOMING, STATUS_NEEDS_HOME, QueueFull, RobotConfig, UR10eController,
    describe_state, fault_names)

from fake_ur_loop import KEEPALIVE, START, _cmds, loop_factory, run_cycles, servo_calls  # noqa: F401

pytestmark = pytest.mark.realtime  # wall-clock deadlines: `make test` runs these alone (pytest.ini)

TOOL = (0.0, 0.0, 0.20, 0.0, 0.0, 0.0)
DOWN = (math.pi, 0.0, 0.0)
HOME_TCP = (0.62, 0.0, 0.30, *DOWN)
HOME_Q = fake_rtde.joints_from_flange(pose_trans(HOME_TCP, pose_inv(TOOL))).tolist()
FAST_HOME = dict(home_joints_rad=HOME_Q, home_speed_rad_s=1.0, home_accel_rad_s2=1.4)


def _until(loop, pred, timeout_s, cmds=None):
    """Cycle the loop (keep-alives after the first batch) until ``pred()`` or the timeout."""
    deadline = time.monotonic() + timeout_s
    first = True
    while time.monotonic() < deadline:
        run_cycles(loop, 1, cmds if first else None)
        first = False
        if pred():
            return True
    return False


def _home(loop, timeout_s=8.0):
    assert _until(loop, lambda: not loop.status & STATUS_HOMING, timeout_s,
                  _cmds((CMD_HOME, [0, 0, 0], 0.0)))


def _servo_orientations(robot):
    return np.array([c[2][0][3:] for c in servo_calls(robot)])


# ------------------------------------------------------------------------------------------------
# 1. wrist snap
# ------------------------------------------------------------------------------------------------

def test_a_tool_orientation_taught_180_deg_away_is_never_servoed_until_homed(loop_factory):
    """"Tool down" taught as (0, pi, 0) while the config says (pi, 0, 0): 180 deg of yaw. Sending
    the configured orientation at once would ask the wrist to flip in one 4 ms cycle (the fake,
    like a UR, protective-stops on that); the controller refuses to servo until homed."""
    loop, robot = loop_factory(fake=dict(start_tcp_pose=(*START, 0.0, math.pi, 0.0)), **FAST_HOME)
    assert loop.status & STATUS_NEEDS_HOME and loop.home_reason & HOME_ORIENTATION
    assert loop.orientation_error_deg == pytest.approx(180.0, abs=0.5)
    run_cycles(loop, 60, _cmds((CMD_SCHEDULE, [0.6, 0.0, 0.40], time.monotonic() + 0.5)))
    assert servo_calls(robot) == [] and not robot.protective_stopped
    assert loop.n_dropped_faulted == 1  # the target was refused, not queued for later
    assert "NEEDS HOME" in describe_state(loop.ring.get_last())
    # the operator confirms: a slow joint move to the configured home
    _home(loop)
    (move,) = [c for c in robot.calls if c[0] == "moveJ"]
    assert move[2][0] == pytest.approx(HOME_Q) and move[2][1] == 1.0 and move[2][3] is True
    assert not loop.status & STATUS_NEEDS_HOME and not robot.protective_stopped
    assert rotation_angle_between(robot.tcp[3:], DOWN) < 1e-6
    assert np.allclose(robot.tcp[:3], HOME_TCP[:3], atol=1e-6)
    # now it servoes, in the tool orientation, without a stop
    goal = [0.62, 0.05, 0.30]
    assert _until(loop, lambda: np.linalg.norm(robot.tcp[:3] - goal) < 5e-3, 5.0,
                  _cmds((CMD_SCHEDULE, goal, time.monotonic() + 0.3)))
    rots = _servo_orientations(robot)
    assert len(rots) > 50 and all(rotation_angle_between(r, DOWN) < 1e-6 for r in rots)
    assert not robot.protective_stopped


def test_a_small_orientation_offset_is_turned_out_slowly_from_the_actual_one(loop_factory):
    """Within the tolerance the arm servoes at once, and the commanded orientation starts at the
    actual one and turns toward the configured one at robot.max_rot_speed_rad_s: no step."""
    yaw = math.radians(3.0)
    start_rot = pose_trans((0, 0, 0, 0, 0, yaw), (0, 0, 0, *DOWN))[3:]
    loop, robot = loop_factory(fake=dict(start_tcp_pose=(*START, *start_rot)),
                               max_rot_speed_rad_s=0.3)
    assert not loop.status & STATUS_NEEDS_HOME
    run_cycles(loop, 100, _cmds((CMD_SCHEDULE, START, time.monotonic() + 0.1)))
    rots = _servo_orientations(robot)
    assert rotation_angle_between(rots[0], start_rot) < 0.3 * 0.004 + 1e-9
    steps = [rotation_angle_between(a, b) for a, b in zip(rots[:-1], rots[1:])]
    assert max(steps) <= 0.3 * 0.004 + 1e-9
    assert rotation_angle_between(rots[-1], DOWN) < 1e-6  # 3 deg at 0.3 rad/s: 0.17 s
    assert not robot.protective_stopped


# ------------------------------------------------------------------------------------------------
# 2. box jump
# ------------------------------------------------------------------------------------------------

def test_an_arm_parked_outside_the_box_is_not_pulled_to_its_boundary(loop_factory):
    """Parked above the box: the old limiter clamped its output and jumped 0.2 m in one cycle.
    Now nothing is sent until homed; afterwards every servo step is a speed-limited one."""
    park = (0.55, 0.0, 1.20)
    loop, robot = loop_factory(fake=dict(start_tcp_pose=(*park, *DOWN)),
                               workspace_high_m=(1.0, 0.7, 1.0), **FAST_HOME)
    assert loop.status & STATUS_NEEDS_HOME and loop.home_reason & HOME_OUTSIDE_BOX
    run_cycles(loop, 40, _cmds((CMD_SCHEDULE, [0.55, 0.0, 0.9], time.monotonic() + 0.5)))
    assert servo_calls(robot) == []
    assert np.allclose(robot.tcp[:3], park, atol=1e-9)
    _home(loop)
    assert not loop.status & STATUS_NEEDS_HOME
    here = robot.tcp[:3].copy()
    run_cycles(loop, 200, _cmds((CMD_SCHEDULE, [0.55, 0.0, 0.95], time.monotonic() + 0.3)))
    pos = np.array([c[2][0][:3] for c in servo_calls(robot)])
    v_max, dt = loop.cfg.max_speed_mps, loop.cfg.dt_s
    assert np.linalg.norm(pos[0] - here) <= v_max * dt + 1e-9  # starts at the actual pose
    assert np.max(np.linalg.norm(np.diff(pos, axis=0), axis=1)) <= v_max * dt + 1e-9
    assert not robot.protective_stopped


# ------------------------------------------------------------------------------------------------
# 3. TCP and payload after a recovery
# ------------------------------------------------------------------------------------------------

def test_recovery_sets_tcp_offset_and_payload_again_and_reads_them_back(loop_factory):
    """A re-uploaded script runs with the installation's TCP and payload (the fake resets them):
    recovery sets both again and verifies them, so later targets are not off by the tool."""
    loop, robot = loop_factory(tcp_offset=TOOL, payload_kg=4.0)
    run_cycles(loop, 20)
    before = robot.tcp[:3].copy()
    robot.raise_protective_stop("test collision")
    run_cycles(loop, 2)  # latched; a recovery asked for before that would be ignored
    assert _until(loop, lambda: not loop.faults, 3.0, _cmds((CMD_RECOVER, [0, 0, 0], 0.0)))
    names = [c[0] for c in robot.calls]
    i = len(names) - 1 - names[::-1].index("reuploadScript")
    assert "setTcp" in names[i:] and "setPayload" in names[i:]
    assert robot.tcp_offset == list(TOOL) and robot.payload[0] == 4.0
    assert np.allclose(robot.tcp[:3], before, atol=1e-6)  # the same TCP, not the flange
    goal = [0.55, 0.05, 0.42]  # reached: the TCP, not the flange, goes where targets say
    assert _until(loop, lambda: np.linalg.norm(robot.tcp[:3] - goal) < 5e-3, 5.0,
                  _cmds((CMD_SCHEDULE, goal, time.monotonic() + 0.3)))


def test_recovery_refuses_when_the_tcp_offset_does_not_read_back(loop_factory, caplog):
    loop, robot = loop_factory(tcp_offset=TOOL)
    robot.raise_protective_stop("test collision")
    run_cycles(loop, 2)
    loop.backend.ctrl.getTCPOffset = lambda: [0.0] * 6  # the setting did not take
    with caplog.at_level(logging.ERROR, "chicgrasp.ur10e"):
        _until(loop, lambda: False, 0.6, _cmds((CMD_RECOVER, [0, 0, 0], 0.0)))
    assert loop.faults and loop.status & STATUS_FAULT
    assert any("reads back" in r.getMessage() for r in caplog.records)


# ------------------------------------------------------------------------------------------------
# 4. loss of control is seen and latched
# ------------------------------------------------------------------------------------------------

def test_a_host_stall_past_the_rtde_watchdog_is_latched_as_program_stopped(loop_factory):
    loop, robot = loop_factory(rtde_watchdog_hz=10.0)
    run_cycles(loop, 20, _cmds((CMD_SCHEDULE, [0.55, 0.05, 0.45], time.monotonic() + 1.0)))
    time.sleep(0.25)  # the host stalls: no servo cycle for 250 ms > 100 ms
    run_cycles(loop, 1)
    assert "program_stopped" in loop.faults and loop.status & STATUS_FAULT
    assert loop.ring.get_last()["fault_bits"] & FAULT_BIT["program_stopped"]
    frozen, n_servo = loop.limiter.pos.copy(), len(servo_calls(robot))
    run_cycles(loop, 50, _cmds((CMD_SCHEDULE, [0.6, 0.1, 0.45], time.monotonic() + 0.1)))
    assert np.allclose(loop.limiter.pos, frozen) and len(servo_calls(robot)) == n_servo
    assert loop.n_dropped_faulted == 1  # the target after the fault was refused
    # the operator recovers: the script is uploaded again and servoing resumes
    assert _until(loop, lambda: not loop.faults, 2.0, _cmds((CMD_RECOVER, [0, 0, 0], 0.0)))
    assert robot.program_running and "reuploadScript" in [c[0] for c in robot.calls]
    run_cycles(loop, 100, _cmds((CMD_SCHEDULE, [0.55, 0.05, 0.45], time.monotonic() + 0.2)))
    assert len(servo_calls(robot)) > n_servo + 50 and not loop.faults


def test_a_pendant_stop_is_latched_not_ignored(loop_factory):
    loop, robot = loop_factory()
    run_cycles(loop, 10)
    robot.stop_program("stop pressed on the pendant")
    run_cycles(loop, 2)
    assert fault_names(loop.ring.get_last()["fault_bits"]) == ["program_stopped"]
    assert "program_stopped" in describe_state(loop.ring.get_last())


def test_a_safeguard_stop_holds_the_fault_until_released_and_recovered(loop_factory):
    loop, robot = loop_factory()
    run_cycles(loop, 10)
    robot.set_safeguard_stop(True)
    run_cycles(loop, 2)
    assert {"safeguard_stop", "program_stopped"} <= loop.faults
    # recovery cannot succeed while the guard is open: the fault stays
    assert not _until(loop, lambda: not loop.faults, 0.5, _cmds((CMD_RECOVER, [0, 0, 0], 0.0)))
    robot.set_safeguard_stop(False)
    assert _until(loop, lambda: not loop.faults, 2.0)  # the same request completes
    assert robot.program_running


def test_an_emergency_stop_needs_power_on_before_recovery(loop_factory):
    loop, robot = loop_factory()
    run_cycles(loop, 10)
    robot.set_emergency_stop(True)
    run_cycles(loop, 2)
    assert {"emergency_stop", "program_stopped", "robot_not_running"} <= loop.faults
    robot.set_emergency_stop(False)
    assert not _until(loop, lambda: not loop.faults, 0.5, _cmds((CMD_RECOVER, [0, 0, 0], 0.0)))
    robot.power_on()
    assert _until(loop, lambda: not loop.faults, 2.0)


def test_a_lost_connection_is_latched_and_logged_at_a_bounded_rate(loop_factory, caplog):
    """250 failures a second must not become 250 log lines a second."""
    loop, robot = loop_factory()
    read = loop.backend.read

    def broken():
        raise RuntimeError("RTDE receive: connection reset")

    loop.backend.read = broken
    with caplog.at_level(logging.WARNING, "chicgrasp.ur10e"):
        for _ in range(500):
            loop.cycle(_cmds())
    failures = [r for r in caplog.records if "reading the robot state failed" in r.getMessage()]
    assert 1 <= len(failures) <= 2
    assert "connection_lost" in loop.faults
    loop.backend.read = read
    assert _until(loop, lambda: not loop.faults, 2.0, _cmds((CMD_RECOVER, [0, 0, 0], 0.0)))


# ------------------------------------------------------------------------------------------------
# 5. timed execution: no stop-and-go between chunks
# ------------------------------------------------------------------------------------------------

class ClockCell:
    """A cell on a virtual clock that runs while the policy thinks; it records when each target
    is executed (replacing what was scheduled from a new chunk's first target on)."""

    control_dt_s = 0.1

    def __init__(self):
        self.t = 0.0
        self.plan_t, self.plan_a = np.zeros(0), np.zeros((0, 5))
        self.executed: list[float] = []
        self.pos = np.array([0.5, 0.0, 0.3])

    def now(self):
        return self.t

    def reset(self, seed=None, **kw):
        return self.get_obs()

    def get_obs(self):
        return {"timestamp": np.array([self.t - 0.035]),  # a camera frame 35 ms old
                "robot_eef_pos": self.pos[None].copy(), "jaw_state": np.zeros((1, 2))}

    def exec_actions(self, actions, ts):
        keep = self.plan_t < ts[0]
        self.plan_t = np.concatenate([self.plan_t[keep], ts])
        self.plan_a = np.concatenate([self.plan_a[keep], actions])

    def wait_until(self, t):
        self.t = max(self.t, t)
        done = self.plan_t <= self.t + 1e-12
        self.executed += self.plan_t[done].tolist()
        if done.any():
            self.pos = self.plan_a[done][-1, :3]
        self.plan_t, self.plan_a = self.plan_t[~done], self.plan_a[~done]

    def info(self):
        return {"success": False, "failure_reason": None}


class ThinkingAgent:
    """An 8-step chunk along +x after ``latency_s`` of (virtual) inference time."""

    def __init__(self, cell, latency_s):
        self.cell, self.latency_s = cell, latency_s

    def reset(self):
        pass

    def act(self, obs):
        self.cell.wait_until(self.cell.t + self.latency_s)  # the arm keeps executing meanwhile
        p = obs["robot_eef_pos"][-1]
        return np.array([[p[0] + 0.01 * k, p[1], p[2], 0, 0] for k in range(1, 9)])


@pytest.mark.parametrize("latency_s", [0.05, 0.25, 0.45])
def test_timed_execution_never_pauses_between_chunks_where_chunk_mode_does(latency_s):
    gaps = {}
    for timing in ("chunk", "timed"):
        cell = ClockCell()
        ctrl = HybridController(cell, HybridConfig(max_pick_time_s=6.0, settle_s=0.0,
                                                   timing=timing))
        result = ctrl.run_episode(ThinkingAgent(cell, latency_s))
        gaps[timing] = float(np.max(np.diff(cell.executed)))
        if timing == "timed":
            t = result.timing
            assert t["max_gap_periods"] == pytest.approx(gaps["timed"] / 0.1)
            assert t["inference_p50_s"] == pytest.approx(latency_s + 0.035)
            assert latency_s < t["obs_to_action_p50_s"] <= latency_s + 0.035 + 0.1 + 1e-9
    assert gaps["timed"] <= 2 * 0.1 + 1e-9  # the goal: no gap above 2 control periods
    assert gaps["chunk"] == pytest.approx(0.1 + latency_s)  # stop-and-go: dt plus inference


def test_timed_execution_fires_the_stable_grasp_on_executed_steps():
    """The detector counts what was executed: a chunk tail replaced before its time never fires it."""
    cell = ClockCell()

    class Closing(ThinkingAgent):
        calls = 0

        def act(self, obs):
            chunk = super().act(obs)
            Closing.calls += 1
            chunk[5:, 3:] = 1.0 if Closing.calls >= 3 else 0.0  # closes late in the third chunk
            return chunk

    result = HybridController(cell, HybridConfig(max_pick_time_s=6.0, settle_s=0.0,
                                                 timing="timed")).run_episode(
        Closing(cell, 0.15))
    assert result.stable_grasp
    closed = [c for c in result.commanded_jaws if c[1] == 1 and c[2] == 1]
    assert len(closed) >= 3 and result.n_pick_steps == len(result.commanded_jaws) - len(
        [c for c in result.commanded_jaws if c[0] > result.commanded_jaws[result.n_pick_steps - 1][0]])


def test_timed_execution_observes_once_a_period_when_frames_are_older_than_a_period():
    """A one-step agent (the scripted expert on the real stack) with frames 150 ms old: each frame's
    first action is already due, and re-observing at the frame's stamp + one period would infer on
    the same frame again at once. The loop observes once a period, one action each."""
    class OldFrames(ClockCell):
        def get_obs(self):
            obs = super().get_obs()
            obs["timestamp"] = np.array([self.t - 0.15])
            return obs

    class OneStep:
        calls = 0

        def reset(self):
            pass

        def act(self, obs):
            OneStep.calls += 1
            assert OneStep.calls < 1000, "re-inferring the same frame in a tight loop"
            p = obs["robot_eef_pos"][-1]
            return np.array([[p[0] + 0.01, p[1], p[2], 0, 0]])

    cell = OldFrames()
    result = HybridController(cell, HybridConfig(max_pick_time_s=3.0, settle_s=0.0,
                                                 timing="timed")).run_episode(OneStep())
    assert OneStep.calls == pytest.approx(30, abs=2)  # 3 s at 10 Hz
    assert result.n_pick_steps == pytest.approx(30, abs=2)
    assert result.timing["max_gap_periods"] <= 1.0 + 1e-9


# ------------------------------------------------------------------------------------------------
# 6. the command queue has one producer: every thread goes through one lock
# ------------------------------------------------------------------------------------------------

def test_commands_sent_from_several_threads_are_never_lost():
    robot = UR10eController(RobotConfig(backend="fake_rtde", ip="threads"))  # not started
    got: list[float] = []
    done = threading.Event()

    def consume():
        while not done.is_set() or len(robot.commands):
            got.extend(robot.commands.get_all()["t"].tolist())

    def produce(offset):
        for i in range(3000):
            while True:
                try:
                    robot.schedule_waypoint([0.5, 0.0, 0.3], offset + i)
                    break
                except QueueFull:
                    time.sleep(0.0005)

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible
    try:
        consumer = threading.Thread(target=consume)
        producers = [threading.Thread(target=produce, args=(k * 10_000,)) for k in range(3)]
        consumer.start()
        for p in producers:
            p.start()
        for p in producers:
            p.join()
        done.set()
        consumer.join()
    finally:
        sys.setswitchinterval(old)
        robot.stop()
    assert sorted(got) == sorted(k * 10_000 + i for k in range(3) for i in range(3000))


# ------------------------------------------------------------------------------------------------
# the clock
# ------------------------------------------------------------------------------------------------

def test_state_is_stamped_on_the_monotonic_clock(loop_factory):
    loop, _ = loop_factory()
    run_cycles(loop, 3)
    s = loop.ring.get_last()
    assert abs(float(s["timestamp"]) - time.monotonic()) < 0.5
    assert abs(float(s["cycle_start_s"]) - time.monotonic()) < 0.5


# ------------------------------------------------------------------------------------------------
# 8. the rehang, played through the servo loop
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("profile", [
    {},  # what the real cell plays by default: rest-to-rest segments at 0.25 m/s
    {"profile": "timed", "speed_scale": 0.25, "swing_period_s": 0.9},  # 0.25 m/s: the loop's 0.3 cap
    # the opt-in fast settings (docs/results/cycle_time_flowing_v2_amd_epyc_avx2): the plan asks
    # 0.55 m/s of the main move, the loop caps it at 0.3 and catches up before the slots
    {"profile": "timed", "speed_scale": 0.55, "swing_period_s": 0.9, "hook_dwell_s": 0.1},
], ids=["segments", "timed_x0.25", "timed_x0.55"])
def test_the_rehang_plays_through_the_servo_loop_on_time_within_the_ur10e_joint_limits(
        loop_factory, monkeypatch, profile):
    """The hybrid controller's rehang, as the real cell feeds it (10 Hz targets handed over
    ``lead_s`` ahead), through the 250 Hz servo loop on its own clock (one cycle a servo period,
    as the controller process runs it): every commanded TCP position, solved through the UR10e's
    kinematics, stays within its joint speed and acceleration limits, the arm is never
    protectively stopped, the TCP is on the hook when the jaws open (they open on the plan's
    clock, wherever the arm is), and the last waypoint is reached within 10 % of the plan's time."""
    from diffusion_policy.action import RehangConfig, RehangTrajectory
    from diffusion_policy.control.trajectory import MotionLimits, check_joint_limits
    from diffusion_policy.env.real import ur10e_controller

    grasp = (0.80, 0.05, 0.05)
    traj = RehangTrajectory(grasp, RehangConfig(**profile))  # planned first: the robot's watchdog
    times, actions = traj.sample(0.1)  # runs on the wall clock from the connection on
    clock = [1000.0]
    monkeypatch.setattr(ur10e_controller, "now_s", lambda: clock[0])
    loop, robot = loop_factory(fake=dict(start_tcp_pose=(*grasp, *DOWN)))
    dt = loop.cfg.dt_s
    lead_s, t0 = 0.25, clock[0] + 0.3
    stamps, pending = t0 + times, list(range(len(times)))
    end = np.asarray(actions[-1, :3])
    path, reached = [], None
    while clock[0] < t0 + 1.3 * traj.duration_s + 1.0:
        due = [i for i in pending if stamps[i] <= clock[0] + lead_s]
        pending = pending[len(due):]
        rows = [(CMD_SCHEDULE, actions[i, :3], stamps[i]) for i in due]
        loop.cycle(_cmds(*rows) if rows else KEEPALIVE)
        path.append(loop.limiter.pos.copy())
        clock[0] += dt
        if not pending and np.linalg.norm(path[-1] - end) < 1e-3:
            reached = clock[0] - t0
            break
    assert not robot.protective_stopped and not loop.status & STATUS_FAULT, (
        sorted(loop.faults))
    assert reached is not None, "the arm never reached the rehang's last waypoint"
    assert reached <= 1.1 * traj.duration_s, (reached, traj.duration_s)
    # the commanded path (one servoL a period), resampled every 20 ms, in joint space
    p = np.asarray(path)
    t = np.arange(len(p)) * dt
    grid = np.arange(0.0, t[-1], 0.02)
    chk = check_joint_limits(grid, np.stack([np.interp(grid, t, p[:, k]) for k in range(3)], 1),
                             MotionLimits())
    assert chk.within, (chk.max_speed_frac, chk.max_accel_frac)
    k_open = int(round((0.3 + traj.waypoint_times_s[traj.names.index("hook")]) / dt))
    assert np.linalg.norm(p[k_open] - traj.waypoints[traj.names.index("hook"), :3]) < 2e-3
    # within the loop's speed cap the arm follows the plan (measured: 12 mm and 9 mm at most,
    # the blend window's smoothing); the x0.55 plan is left up to 124 mm behind mid-transfer
    lag = np.linalg.norm(p - traj.at(t - 0.3)[:, :3], axis=1)
    if profile.get("speed_scale", 0.25) <= 0.25:
        assert lag.max() < 0.02, lag.max()
