"""The real-cell stack without hardware: UR10e controller on a faithful ur_rtde fake and on the sim
cell, cameras, real cell, fault handling, demo_real.py / eval_real.py end to end on robot=sim."""
import inspect
import json
import math
import os
import re
import signal
import time

import numpy as np
import pytest

from diffusion_policy.common.shm_ring import SharedRing
from diffusion_policy.env.real import fake_rtde
from diffusion_policy.env.real.session import StatusLine
from diffusion_policy.env.sim.presets import merge_cell, preset_settings
from diffusion_policy.env.real.ur10e_controller import (
    CMD_HOLD, CMD_KEEPALIVE, CMD_RECOVER, CMD_SCHEDULE, STATE_SPECS, STATUS_PROTECTIVE_STOP,
    STATUS_WATCHDOG_HOLD, ControlLoop, RobotConfig, UR10eController, WaypointInterpolator,
    make_backend)

from fake_ur_loop import (KEEPALIVE, NO_CMDS, START, _cmds, loop_factory,  # noqa: F401
                          run_cycles, servo_calls)

pytestmark = pytest.mark.realtime  # wall-clock deadlines: `make test` runs these alone (pytest.ini)


# ------------------------------------------------------------------------------------------------
# ur_rtde fake is faithful to the library it stands for
# ------------------------------------------------------------------------------------------------

def _pybind_arity(doc: str) -> int:
    """Number of parameters after self in a pybind11 signature line."""
    head = doc.strip().splitlines()[0]
    params = head[head.index("(") + 1:head.rindex(")")]
    params = re.sub(r"\[[^\]]*\]", "", params)  # default lists contain commas
    return len([p for p in params.split(",") if p.strip()]) - 1


@pytest.mark.parametrize("module,cls,methods", [
    ("rtde_control", "RTDEControlInterface",
     ["servoL", "servoStop", "initPeriod", "waitPeriod", "setPayload", "setTcp", "stopScript",
      "disconnect", "reuploadScript", "isProgramRunning", "triggerProtectiveStop", "moveL",
      "setWatchdog", "kickWatchdog"]),
    ("rtde_receive", "RTDEReceiveInterface",
     ["getActualQ", "getActualTCPPose", "getSafetyStatusBits", "isProtectiveStopped",
      "getTimestamp", "disconnect"]),
    ("dashboard_client", "DashboardClient",
     ["connect", "unlockProtectiveStop", "closeSafetyPopup", "disconnect"]),
])
def test_fake_rtde_matches_the_real_ur_rtde_signatures(module, cls, methods):
    real_mod = pytest.importorskip(module)
    real, fake = getattr(real_mod, cls), getattr(fake_rtde, cls)
    for name in methods + ["__init__"]:
        doc = getattr(real, name).__doc__
        if "Overloaded function" in doc:
            doc = doc.split("\n2. ")[1]  # moveL: the pose overload is the one we use
        n_fake = len(inspect.signature(getattr(fake, name)).parameters) - 1
        assert _pybind_arity(doc) == n_fake, f"{cls}.{name}: real {doc.splitlines()[0]}"
    # ur_rtde's servoL and setPayload are positional-only (pybind11 arg0..): so is the fake
    robot = fake_rtde.install_fake_robot("sig-check")
    c = fake_rtde.RTDEControlInterface("sig-check", 250.0)
    with pytest.raises(TypeError):
        c.servoL(pose=[0] * 6, speed=0.5, acceleration=0.5, time_s=0.004, lookahead_time=0.1,
                 gain=300)
    with pytest.raises(TypeError):
        c.setPayload(4.0)  # both mass and cog are required
    assert robot is fake_rtde._ROBOTS["sig-check"]
    with pytest.raises(RuntimeError, match="Could not connect"):
        fake_rtde.RTDEControlInterface("nobody-home", 250.0)


def test_fake_robot_follows_a_moderate_jump_and_protective_stops_beyond_its_speed_limit():
    """Like a UR: a 5 cm servo jump is followed (0.5 m/s over the lookahead); a 30 cm one would
    need 3 m/s at the TCP, above the safety limit: protective stop, script ended."""
    fake_rtde.install_fake_robot("jumpy", fake_rtde.FakeURConfig(start_tcp_pose=(*START, 3.14, 0, 0)))
    c = fake_rtde.RTDEControlInterface("jumpy", 250.0)
    r = fake_rtde.RTDEReceiveInterface("jumpy")
    assert c.setTcp([0, 0, 0.2, 0, 0, 0])
    assert c.servoL([0.55, 0.05, 0.45, 3.14, 0, 0], 0.5, 0.5, 0.004, 0.1, 300)
    assert not r.isProtectiveStopped() and r.getActualTCPPose()[1] > 0.0
    assert not c.servoL([0.85, 0.0, 0.44, 3.14, 0, 0], 0.5, 0.5, 0.004, 0.1, 300)
    assert r.isProtectiveStopped() and r.getSafetyStatusBits() & fake_rtde.SAFETY_BIT_PROTECTIVE_STOP
    assert not c.isProgramRunning()


# ------------------------------------------------------------------------------------------------
# Control loop behaviour (in-process, on the fake robot)
# ------------------------------------------------------------------------------------------------

def test_waypoint_is_reached_smoothly_with_fixed_top_down_orientation(loop_factory):
    loop, robot = loop_factory()
    goal = np.array([0.60, 0.05, 0.40])
    path = run_cycles(loop, 250, _cmds((CMD_SCHEDULE, goal, time.monotonic() + 0.3)))
    assert np.allclose(path[-1], goal, atol=1e-3)
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() <= loop.cfg.max_speed_mps * loop.cfg.dt_s + 1e-9
    calls = servo_calls(robot)
    assert len(calls) == 250
    for _, _, (pose, speed, accel, dt, lookahead, gain) in calls:
        assert np.allclose(pose[3:], [math.pi, 0, 0]) and dt == pytest.approx(0.004)
        assert lookahead == loop.cfg.lookahead_s and gain == loop.cfg.gain
    assert not robot.protective_stopped


def test_payload_and_tcp_offset_from_config_are_set_before_servoing(loop_factory):
    loop, robot = loop_factory(payload_kg=4.0, payload_cog_m=(0.0, 0.01, 0.09),
                               tcp_offset=(0, 0, 0.23, 0, 0, 0))
    run_cycles(loop, 3)
    names = [c[0] for c in robot.calls]
    assert names.index("setPayload") < names.index("servoL")
    assert names.index("setTcp") < names.index("servoL")
    assert robot.payload == (4.0, [0.0, 0.01, 0.09])
    assert robot.tcp_offset == [0, 0, 0.23, 0, 0, 0]
    assert robot.calls[0][2] == [robot.hostname, 250.0]  # RTDEControlInterface(ip, 250.0)
    # the robot-side RTDE watchdog is armed and kicked every servo cycle
    assert names.index("setWatchdog") < names.index("servoL") and robot.watchdog_kicks == 3


@pytest.mark.parametrize("bad", [[np.nan, 0.0, 0.4], [0.5, np.inf, 0.4], [0.5, 0.0, 1e6]])
def test_nan_inf_and_huge_targets_are_rejected_and_hold_position(loop_factory, bad, caplog):
    loop, robot = loop_factory()
    run_cycles(loop, 5)
    here = loop.limiter.pos.copy()
    path = run_cycles(loop, 20, _cmds((CMD_SCHEDULE, bad, time.monotonic() + 0.1)))
    assert loop.n_rejected == 1
    assert np.allclose(path, here, atol=1e-12)
    assert all(np.all(np.isfinite(c[2][0])) for c in servo_calls(robot))
    assert "rejected target" in caplog.text
    state = loop.ring.get_last()
    assert state["n_rejected"] == 1


def test_target_jump_is_rate_limited_and_never_trips_the_robot(loop_factory):
    loop, robot = loop_factory(max_speed_mps=0.25, max_accel_mps2=1.0)
    jump = np.array([0.85, 0.3, 0.45])  # 0.42 m away, "now"
    path = run_cycles(loop, 60, _cmds((CMD_SCHEDULE, jump, time.monotonic() + 0.005)))
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() <= 0.25 * 0.004 + 1e-9
    accel = np.abs(np.diff(steps)) / 0.004 ** 2
    assert accel.max() <= 1.0 + 1e-6
    assert not robot.protective_stopped  # unlimited, this jump is a protective stop (test above)
    assert np.linalg.norm(path[-1] - START) < 0.1  # still on its way


def test_targets_outside_the_workspace_are_clamped_into_it(loop_factory):
    loop, robot = loop_factory(workspace_low_m=(0.3, -0.4, 0.35), workspace_high_m=(0.8, 0.4, 0.9))
    path = run_cycles(loop, 200, _cmds((CMD_SCHEDULE, [0.55, 0.0, 0.10], time.monotonic() + 0.2)))
    assert path[:, 2].min() >= 0.35 - 1e-12
    assert path[-1][2] == pytest.approx(0.35)
    assert loop.box.report.n_box_clamped > 0
    assert min(c[2][0][2] for c in servo_calls(robot)) >= 0.35 - 1e-12


def test_stale_targets_are_dropped(loop_factory):
    loop, _ = loop_factory()
    path = run_cycles(loop, 20, _cmds((CMD_SCHEDULE, [0.6, 0.0, 0.45], time.monotonic() - 0.5)))
    assert loop.n_stale == 1 and np.allclose(path, START)


def test_watchdog_holds_when_commands_stop_arriving(loop_factory):
    loop, _ = loop_factory(watchdog_timeout_s=0.15)
    far = np.array([0.55, 0.3, 0.45])
    run_cycles(loop, 5, _cmds((CMD_SCHEDULE, far, time.monotonic() + 2.0)))
    path = run_cycles(loop, 100, keepalive=False)  # 0.4 s without any command
    assert loop.status & STATUS_WATCHDOG_HOLD
    assert np.linalg.norm(path[-1] - far) > 0.2  # it did not carry on to the far target
    assert np.linalg.norm(path[-1] - path[-10]) < 1e-6  # it stopped
    run_cycles(loop, 2)
    assert not loop.status & STATUS_WATCHDOG_HOLD


def test_hold_command_brakes_to_a_stop_within_the_acceleration_limit(loop_factory):
    loop, _ = loop_factory(max_speed_mps=0.25, max_accel_mps2=1.0)
    far = np.array([0.55, 0.35, 0.45])
    moving = run_cycles(loop, 120, _cmds((CMD_SCHEDULE, far, time.monotonic() + 1.5)))
    v = np.linalg.norm(moving[-1] - moving[-2]) / 0.004
    assert v > 0.05
    path = run_cycles(loop, 150, _cmds((CMD_HOLD, [0, 0, 0], 0.0)))
    travelled = np.linalg.norm(path[-1] - moving[-1])
    assert travelled <= v * v / (2 * 1.0) + 1e-3  # braking distance, no further
    assert np.linalg.norm(path[-1] - path[-20]) < 1e-6 and np.linalg.norm(path[-1] - far) > 0.1


def test_protective_stop_halts_servoing_and_recovers_only_on_request(loop_factory):
    loop, robot = loop_factory()
    run_cycles(loop, 10, _cmds((CMD_SCHEDULE, [0.55, 0.1, 0.45], time.monotonic() + 1.0)))
    robot.raise_protective_stop("test collision")
    n_before = len(servo_calls(robot))
    run_cycles(loop, 60, _cmds((CMD_SCHEDULE, [0.7, 0.1, 0.45], time.monotonic() + 0.2)))
    assert loop.status & STATUS_PROTECTIVE_STOP
    assert loop.ring.get_last()["status"] & STATUS_PROTECTIVE_STOP
    assert loop.ring.get_last()["safety_bits"] & fake_rtde.SAFETY_BIT_PROTECTIVE_STOP
    assert len(servo_calls(robot)) == n_before  # nothing sent while stopped
    assert "unlockProtectiveStop" not in [c[0] for c in robot.calls]  # never automatic
    stopped_at = np.asarray(robot.tcp[:3]).copy()
    run_cycles(loop, 100, _cmds((CMD_RECOVER, [0, 0, 0], 0.0)))  # 0.4 s > unlock delay 0.2 s
    names = [c[0] for c in robot.calls]
    assert "unlockProtectiveStop" in names and "reuploadScript" in names
    assert names.index("setWatchdog", names.index("reuploadScript")) > 0  # re-armed
    assert not loop.status & STATUS_PROTECTIVE_STOP and not robot.protective_stopped
    # resumed holding where the arm is, not toward the target it stopped on
    assert np.allclose(loop.limiter.pos, stopped_at, atol=1e-6)
    assert loop.n_protective_stops == 1


# ------------------------------------------------------------------------------------------------
# The controller process
# ------------------------------------------------------------------------------------------------

def test_controller_process_streams_state_and_stops_cleanly_on_sigterm(tmp_path):
    record = tmp_path / "calls.json"
    cfg = RobotConfig(backend="fake_rtde", ip="fake-proc",
                      fake=dict(start_tcp_pose=(*START, math.pi, 0, 0), record_path=str(record)))
    robot = UR10eController(cfg).start()
    try:
        t0 = time.monotonic()
        robot.schedule_waypoint([0.6, 0.0, 0.42], t0 + 0.3)

        def arrived():  # ~0.8 s on an idle machine (the 0.3 m/s cap and 0.4 s smoothing)
            robot.keepalive()
            time.sleep(0.05)
            return np.allclose(robot.get_state()["robot_eef_pos"], [0.6, 0.0, 0.42], atol=2e-3)

        assert _wait_for(arrived, 10.0), robot.get_state()["robot_eef_pos"]
        hist = robot.get_state_k(100)
        assert np.all(np.diff(hist["timestamp"]) > 0)
        assert hist["robot_joint_pos"].shape == (100, 6)
        os.kill(robot.process.pid, signal.SIGTERM)
        robot.process.join(5)
        assert robot.process.exitcode == 0
    finally:
        robot.stop()
    calls = [c[0] for c in json.loads(record.read_text())["calls"]]
    assert calls[-1] == "disconnect" and "servoStop" in calls  # parked the arm on the way out


def test_controller_start_failure_is_one_clear_error():
    cfg = RobotConfig(backend="rtde", ip="127.0.0.1")  # nothing listens: ur_rtde cannot connect
    pytest.importorskip("rtde_control")
    with pytest.raises(RuntimeError, match="failed to start"):
        UR10eController(cfg).start(timeout_s=30)


def test_bad_robot_config_names_the_key():
    with pytest.raises(ValueError, match="robot.lookahead_s"):
        RobotConfig.from_dict({"lookahead_s": 0.5})
    with pytest.raises(ValueError, match="unknown key"):
        RobotConfig.from_dict({"speed": 1})


def test_interpolator_blend_never_overshoots_and_limits_acceleration():
    w, dt = 0.2, 0.004
    it = WaypointInterpolator(0.0, [0, 0, 0])
    for k in range(1, 6):  # a zig-zag of waypoints
        it.schedule([0.05 * k, 0.04 * (k % 2), 0], 0.15 * k, 0.0, 0.3, keep_past_s=w)
    pts = np.array([it.smoothed(i * dt, w) for i in range(300)])
    assert pts[:, 1].max() <= 0.04 + 1e-12 and pts[:, 1].min() >= -1e-12
    v = np.diff(pts, axis=0) / dt
    a = np.linalg.norm(np.diff(v, axis=0), axis=1) / dt
    assert a.max() < 2 * 0.3 / w + 1e-6
    assert np.allclose(pts[-1], [0.25, 0.04, 0.0])


# ------------------------------------------------------------------------------------------------
# The real cell on simulated hardware (sim cell in real time, fake jaw board on a pty)
# ------------------------------------------------------------------------------------------------

# The sim hardware runs cell v2's settings (--preset v2): its soft servo and 1x expert are what
# the real cell's default envelope (0.3 m/s, 0.4 s smoothing) was sized for. Cell v3's 4x expert
# and full-speed rehang need the fast preset's real_cell envelope (cycle_time.py --real-cell
# --preset fast, docs/results/fast_preset_5s_v2_amd_epyc_zen1_avx2/).
V2_CELL, V2_EXPERT = preset_settings("v2")
SIM_CELL = dict(robot="sim", cameras=[{"key": "eye_in_hand_rgb"}], obs_hw=[64, 64],
                sim_hardware=dict(unlock_delay_s=0.3, jaw_watchdog_ms=300, cell=V2_CELL))


@pytest.fixture(scope="module")
def sim_cell():
    from diffusion_policy.env.real.real_cell import RealCell

    cell = RealCell(SIM_CELL).start()
    yield cell
    procs = cell.processes()
    cell.close()
    assert all(not p.is_alive() for p in procs), "a device process outlived the cell"


class RecordingStatus(StatusLine):
    """A StatusLine that also keeps what it said and showed (for the assertions)."""

    def __init__(self):
        super().__init__()
        self.said, self.shown = [], []

    def say(self, text):
        self.said.append(text)
        super().say(text)

    def show(self, text, force=False):
        self.shown.append(text)
        super().show(text, force)


def _wait_for(pred, timeout_s):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_sim_cell_observations_are_aligned_with_the_dataset_keys(sim_cell):
    from diffusion_policy.env.base import Cell

    assert isinstance(sim_cell, Cell)
    obs = sim_cell.reset(seed=3)
    assert obs["eye_in_hand_rgb"].shape == (2, 64, 64, 3) and obs["eye_in_hand_rgb"].dtype == np.uint8
    assert obs["robot_joint_pos"].shape == (2, 6) and obs["robot_joint_pos"].dtype == np.float32
    assert obs["robot_eef_pos"].shape == (2, 3) and obs["jaw_state"].shape == (2, 2)
    assert np.allclose(np.diff(obs["timestamp"]), sim_cell.control_dt_s)
    assert abs(sim_cell.now() - obs["timestamp"][-1]) < 1.5
    assert sim_cell.info()["success"] is None and not sim_cell.info()["flagged"]


def test_sim_cell_executes_timestamped_targets_and_drops_stale_ones(sim_cell):
    obs = sim_cell.reset(seed=4)
    p0 = obs["robot_eef_pos"][-1].astype(np.float64)
    t0 = sim_cell.now()
    steps = np.arange(1, 16)
    acts = np.array([[p0[0], p0[1] + 0.004 * k, p0[2] - 0.004 * k, 0, 0] for k in steps])
    stale = np.array([[p0[0] + 0.3, p0[1], p0[2], 1, 1]])
    sim_cell.exec_actions(stale, [t0 - 0.5])  # already over: must never move the arm
    sim_cell.exec_actions(acts, t0 + 0.1 * steps)
    sim_cell.wait_until(t0 + 2.5)
    assert _wait_for(lambda: np.linalg.norm(sim_cell.get_obs()["robot_eef_pos"][-1] - acts[-1, :3])
                     < 0.01, 5.0)
    info = sim_cell.info()
    assert info["n_stale_actions"] == 1 and info["n_sent_targets"] >= 15
    assert sim_cell.get_obs()["jaw_state"][-1].tolist() == [0, 0]  # the stale close never ran


def test_the_scripted_expert_hangs_a_bird_through_the_real_stack_on_the_sim_cells_clock(sim_cell):
    """The expert, reading the simulator's bird (privileged), picks through the 250 Hz controller
    and the jaw board with timed execution, and the rehang plays through ``exec_actions``: the
    bird hangs, and the judge's cycle (first action -> jaws open at the shackle) is the sim cell's
    plus the real stack's latency (measured here: +11 % on this seed, all of it in the pick: the
    camera frame's age and the servo path's smoothing delay the expert's closed loop; the rehang
    matches to 0.05 s)."""
    from diffusion_policy.control.hybrid import HybridConfig, HybridController
    from diffusion_policy.control.scripted_expert import ScriptedExpert
    from diffusion_policy.env.real.sim_hardware import WithGroundTruth
    from diffusion_policy.env.sim import make_sim_cell

    seed, dt = 1000000, sim_cell.control_dt_s
    sim_cell.reset(seed=seed, exemplar="chi_1")
    truth = sim_cell.sim.ground_truth()
    legs_y = truth["oracle_left_leg_pos"][1], truth["oracle_right_leg_pos"][1]
    assert legs_y[0] > legs_y[1] and truth["sim_time_s"] >= 0.0  # the bird, left leg at +y

    def cycle(record):
        info = record["info"].get("sim_info", record["info"])
        return info["release_time_s"] - (record["commanded_jaws"][0][0] - dt
                                         - info.get("clock_at_sim_zero_s", 0.0))

    ctrl = HybridController(sim_cell, HybridConfig(max_pick_time_s=15.0, timing="timed"))
    res = ctrl.run_episode(WithGroundTruth(ScriptedExpert(seed=seed, control_dt_s=dt, **V2_EXPERT),
                                           sim_cell.sim), seed=seed,
                           reset_options={"exemplar": "chi_1"})
    sim_info = res.info["sim_info"]
    assert res.stable_grasp and sim_info["success"], sim_info["failure_reason"]
    # at most one period missed (2.0 periods can come out as 2.00000000004)
    assert not res.info["faults"] and res.timing["max_gap_periods"] <= 2.0 + 1e-6
    cell = make_sim_cell(V2_CELL)
    try:
        ref = HybridController(cell, HybridConfig(max_pick_time_s=15.0)).run_episode(
            ScriptedExpert(seed=seed, control_dt_s=dt, **V2_EXPERT), seed=seed,
            reset_options={"exemplar": "chi_1"})
    finally:
        cell.close()
    assert ref.success
    real_s, sim_s = cycle(res.to_dict()), cycle(ref.to_dict())
    slip = sim_info["realtime_slip_s"]  # a loaded machine: the sim fell behind real time
    assert sim_s <= real_s <= 1.25 * sim_s + slip, (real_s, sim_s, slip)


def test_jaw_commands_reach_the_sim_gripper_through_the_fake_board(sim_cell):
    obs = sim_cell.reset(seed=5)
    p = obs["robot_eef_pos"][-1]
    before = sim_cell.get_obs()["eye_in_hand_rgb"][-1].astype(int)

    def pixels_changed():
        return int((np.abs(sim_cell.get_obs()["eye_in_hand_rgb"][-1].astype(int) - before)
                    > 10).sum())

    sim_cell.exec_actions(np.array([[*p, 1, 0]]), [sim_cell.now() + 0.1])
    # the board acknowledged the command: ~0.3 s on an idle machine; generous for a loaded one
    # (the board and the sim are processes)
    assert _wait_for(lambda: sim_cell.get_obs()["jaw_state"][-1].tolist() == [1, 0], 10.0)
    # and its valve output drives the sim gripper: the eye-in-hand camera sees the left jaw
    # close (~650 of its 64 x 64 pixels change; with the jaws still, under 100 do)
    assert _wait_for(lambda: pixels_changed() > 300, 10.0), pixels_changed()
    info = sim_cell.sim.info()  # the sim scores it: a jaw closed on air clamps no leg
    assert info["max_legs_clamped"] == 0 and info["failure_reason"] == "missed_leg"


def test_serial_link_lost_mid_episode_flags_it_and_trips_the_board_watchdog(sim_cell):
    from diffusion_policy.env.real.real_cell import FAULT_SERIAL_LINK

    obs = sim_cell.reset(seed=6)
    p = obs["robot_eef_pos"][-1]
    sim_cell.exec_actions(np.array([[*p, 1, 1]]), [sim_cell.now() + 0.1])
    assert _wait_for(lambda: sim_cell.get_obs()["jaw_state"][-1].tolist() == [1, 1], 3.0)
    trips_before = sim_cell.jaws.state().trips
    sim_cell.sim.pull_jaw_cable()
    assert _wait_for(lambda: FAULT_SERIAL_LINK in sim_cell.faults(), 5.0)
    info = sim_cell.info()
    assert info["flagged"] and FAULT_SERIAL_LINK in info["faults"]
    sim_cell.sim.plug_jaw_cable()
    assert _wait_for(lambda: sim_cell.jaws.state().link_ok, 5.0)
    # read back from the board after the event: its watchdog tripped once while the link was
    # down and took its safe state (HOLD: the valves stayed closed)
    st = sim_cell.jaws.state()
    assert (st.mode, st.trips, st.jaws) == ("SAFE", trips_before + 1, (1, 1)), st


def test_camera_stall_flags_the_episode(sim_cell):
    sim_cell.reset(seed=7)
    assert not sim_cell.info()["flagged"]
    sim_cell.sim.stall_camera("eye_in_hand_rgb")
    try:
        assert _wait_for(lambda: "camera_stall:eye_in_hand_rgb" in sim_cell.faults(), 5.0)
        assert sim_cell.info()["flagged"]
    finally:
        sim_cell.sim.resume_camera("eye_in_hand_rgb")
    sim_cell.reset(seed=7)  # waits for the camera to stream again before clearing the faults
    assert not sim_cell.info()["flagged"], sim_cell.info()["faults"]


def test_a_sim_arm_trailing_its_targets_on_a_slow_host_is_late_not_blocked():
    """Physics slower than the wall clock (a busy host) leaves the sim arm behind the controller's
    wall-clock targets by more than ``tracking_stop_m`` while it still moves at full speed: no
    protective stop. A target the arm cannot get nearer to (through the table) stops it."""
    import queue

    from diffusion_policy.common.shm_ring import SharedCommandQueue
    from diffusion_policy.env.real.sim_hardware import (SIM_CMD_SPECS, SIM_TRUTH_SPECS,
                                                        SimHardwareConfig, _SimServer)
    from diffusion_policy.env.real.ur10e_controller import SIM_STATE_SPECS, SIM_TARGET_SPECS

    rings = [SharedRing.create(SIM_TARGET_SPECS, 64), SharedRing.create(SIM_STATE_SPECS, 16),
             SharedRing.create(SIM_TRUTH_SPECS, 16)]
    commands = SharedCommandQueue.create(SIM_CMD_SPECS, 8)
    # cell v2's soft servo (osc_kp 300) trails a fast line by more than the stop distance
    cfg = SimHardwareConfig(cell=merge_cell(V2_CELL, {"exemplar": "chi_1", "cameras": []}))
    server = _SimServer(cfg, rings[0], rings[1], {}, commands, queue.Queue(), rings[2])

    def target(pos):
        rings[0].put({"pos": np.asarray(pos, np.float64), "timestamp": 0.0, "unlock_seq": 0,
                      "restart_seq": 0})

    def tcp():
        return server.cell.get_obs()["robot_eef_pos"][-1].astype(np.float64)

    try:
        home, dt = tcp(), server.cell.control_dt_s
        # the controller streams a 0.25 m/s line in wall time; the host steps the physics 4x
        # slower than real time, so each sim step finds the target 4 control periods further on
        gaps, step_s = [], 4 * dt
        for k in range(1, 13):
            goal = home + np.array([0.0, -min(0.25 * step_s * k, 0.3), 0.0])
            target(goal)
            server.step()
            gaps.append(float(np.linalg.norm(goal - tcp())))
        assert max(gaps) > cfg.tracking_stop_m  # the old rule (gap alone) would have stopped here
        for _ in range(20):  # the line ends: the late arm catches up
            server.step()
        assert server.protective_since is None, "a late arm was taken for a blocked one"
        assert np.linalg.norm(goal - tcp()) < 0.02
        # through the table: the arm goes down until the table holds it, then stops
        target(tcp() + np.array([0.0, 0.0, -0.5]))
        n = 0
        while server.protective_since is None and n < 60:
            server.step()
            n += 1
        assert server.protective_since is not None, "a blocked arm did not protective-stop"
        assert n * dt >= cfg.blocked_after_s
        assert tcp()[2] > 0.0  # held above the table, where it stopped
    finally:
        server.close()
        for r in [*rings, commands]:
            r.close()


def test_a_sim_that_fell_behind_the_wall_clock_says_so_in_one_line():
    from diffusion_policy.env.real.sim_hardware import slip_line

    assert slip_line({"realtime_slip_s": 0.2, "sim_time_s": 9.0}) is None  # a scheduling blip
    assert slip_line(None) is None and slip_line({}) is None  # a real robot has no such info
    line = slip_line({"realtime_slip_s": 23.0, "sim_time_s": 16.0})
    assert "23.0 s behind the wall clock in 16.0 s of sim time" in line and "\n" not in line


def test_protective_stop_is_flagged_and_recovered_on_request(sim_cell):
    from diffusion_policy.env.real.real_cell import FAULT_PROTECTIVE_STOP, CellNotReady

    obs = sim_cell.reset(seed=8)
    p = obs["robot_eef_pos"][-1]
    sim_cell.sim.collide()
    assert _wait_for(lambda: FAULT_PROTECTIVE_STOP in sim_cell.faults(), 5.0)
    with pytest.raises(CellNotReady, match="FAULT protective_stop"):  # no new trial on a fault
        sim_cell.reset(seed=8)
    t = sim_cell.now()
    sim_cell.exec_actions(np.array([[p[0], p[1] + 0.1, p[2], 0, 0]]), [t + 0.3])
    time.sleep(1.0)
    assert np.linalg.norm(sim_cell.get_obs()["robot_eef_pos"][-1] - p) < 0.01  # did not move
    sim_cell.recover_protective_stop()
    assert _wait_for(lambda: not int(sim_cell.robot.get_state()["status"]) & STATUS_PROTECTIVE_STOP,
                     10.0)
    sim_cell.reset(seed=8)
    assert not sim_cell.info()["flagged"]


# ------------------------------------------------------------------------------------------------
# demo_real.py / eval_real.py end to end on simulated hardware
# ------------------------------------------------------------------------------------------------

import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
       "PYTHONPATH": str(REPO), "MUJOCO_GL": "egl"}
SIM_ARGS = ["robot=sim", "cell.cameras=[{key: eye_in_hand_rgb}]", "cell.obs_hw=[64,64]"]
# every 0.6 s the velocity flips between +y/-z and -y/+z, and every 1.2 s both buttons are
# pressed (each press toggles both jaws): any episode longer than ~1.2 s sees both
TELEOP = [[0.6 * i, [0.0, 0.05, -0.02] if i % 2 == 0 else [0.0, -0.05, 0.02],
           [1, 1] if i % 2 == 0 else [0, 0]] for i in range(100)] + [[60.0, [0, 0, 0], [0, 0]]]


def _children_of(pid: int) -> list[int]:
    """Descendant pids of ``pid`` (from /proc)."""
    kids, out = {}, []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d.name))
    todo = [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _alive(pid: int) -> bool:
    try:
        st = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return st != "Z"


def _demo_cmd(tmp_path, keys, store):
    (tmp_path / "teleop.json").write_text(json.dumps(TELEOP))
    (tmp_path / "keys.json").write_text(json.dumps(keys))
    return [sys.executable, "demo_real.py", *SIM_ARGS, f"output={store}", "operator=tester",
            "exemplar=chi_2", "teleop.device=script", f"teleop.script={tmp_path / 'teleop.json'}",
            "keyboard.kind=script", f"keyboard.script={tmp_path / 'keys.json'}",
            f"hydra.run.dir={tmp_path / 'demo_run'}"]


@pytest.fixture(scope="module")
def demo_store(tmp_path_factory):
    """demo_real.py robot=sim: three episodes recorded, the last deleted (Backspace, y)."""
    tmp = tmp_path_factory.mktemp("demo")
    store = tmp / "demos.zarr"
    keys = [[0.3, "c"], [2.8, "s"], [3.0, "c"], [5.0, "s"], [5.2, "c"], [6.0, "s"],
            [6.3, "\x7f"], [6.5, "y"], [6.8, "q"]]
    proc = subprocess.run(_demo_cmd(tmp, keys, store) + ["video=true"], cwd=REPO, env=ENV,
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return store, proc.stderr


def test_demo_real_on_sim_records_two_episodes_in_the_dataset_layout(demo_store):
    from diffusion_policy.common.replay_buffer import ReplayBuffer

    store, log = demo_store
    assert "deleted the last episode" in log
    rb = ReplayBuffer.create_from_path(store, mode="r")
    assert rb.n_episodes == 2
    assert set(rb.keys()) == {"action", "eye_in_hand_rgb", "robot_joint_pos", "robot_eef_pos",
                              "jaw_state", "timestamp"}
    assert rb["eye_in_hand_rgb"].dtype == np.uint8 and rb["eye_in_hand_rgb"].shape[1:] == (64, 64, 3)
    assert rb["action"].dtype == np.float32 and rb["action"].shape[1:] == (5,)
    assert rb["timestamp"].dtype == np.float64 and rb["robot_joint_pos"].shape[1:] == (6,)
    ep = rb.get_episode(0)
    dt = np.diff(ep["timestamp"])
    assert np.median(dt) == pytest.approx(0.1, abs=0.02) and dt.min() > 0  # control frequency
    assert set(np.unique(rb["action"][:, 3:])) <= {0.0, 1.0}
    assert np.any(np.all(rb["action"][:, 3:] == 1.0, axis=1))  # the operator closed both jaws
    assert np.any(np.all(rb["jaw_state"][:] == 1.0, axis=1))  # and the board applied it
    assert np.ptp(ep["action"][:, 1]) > 0.01  # the commanded target moved along y
    assert np.ptp(ep["robot_eef_pos"][:, 1]) > 0.005  # and the arm followed
    meta = rb.episode_meta(0)
    assert meta["operator"] == "tester" and meta["exemplar"] == "chi_2" and meta["robot"] == "sim"
    assert "date" in meta and meta["n_steps"] == len(ep["action"])
    video = Path(str(store) + ".videos") / "episode0000_eye_in_hand_rgb.mp4"
    assert video.exists() and video.stat().st_size > 0


def test_demo_real_episodes_load_in_the_training_dataset(demo_store):
    from diffusion_policy.dataset.replay_dataset import ReplayDataset

    shape_meta = {"obs": {"eye_in_hand_rgb": {"shape": [3, 64, 64], "type": "rgb"},
                          "robot_joint_pos": {"shape": [6], "type": "low_dim"},
                          "jaw_state": {"shape": [2], "type": "low_dim"}},
                  "action": {"shape": [5]}}
    ds = ReplayDataset(str(demo_store[0]), shape_meta, horizon=8, n_obs_steps=2, n_action_steps=4)
    item = ds[0]
    assert item["obs"]["eye_in_hand_rgb"].shape == (2, 3, 64, 64)
    assert item["action"].shape == (8, 5)


@pytest.mark.parametrize("how", ["sigterm", "ctrl_c", "sighup"])
def test_sigterm_or_ctrl_c_stops_every_process_and_keeps_saved_episodes(tmp_path, how, reap_process_group):
    """SIGTERM to the script, Ctrl-C as a terminal sends it (SIGINT to the process group), or an
    SSH session dropping (SIGHUP to the process group): the same clean end."""
    from diffusion_policy.common.replay_buffer import ReplayBuffer

    store = tmp_path / "demos.zarr"
    keys = [[0.3, "c"], [3.5, "s"], [3.8, "c"]]  # the second episode is still recording
    proc = subprocess.Popen(_demo_cmd(tmp_path, keys, store), cwd=REPO, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    reap_process_group(proc)  # on failure the whole session goes: the device processes too
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if "episode 1: recording" in line:
            break
    time.sleep(1.0)
    children = _children_of(proc.pid)
    assert proc.poll() is None, "demo_real exited early:\n" + "".join(lines)
    # controller, camera, sim hardware, fake board (+ resource tracker)
    assert len(children) >= 3, "".join(lines)
    if how == "sigterm":
        proc.send_signal(signal.SIGTERM)
    else:
        os.killpg(proc.pid, signal.SIGHUP if how == "sighup" else signal.SIGINT)
    _, rest = proc.communicate(timeout=60)
    assert proc.returncode == 0, "".join(lines) + rest
    assert "interrupted" in rest
    assert _wait_for(lambda: not any(_alive(c) for c in children), 10.0), "orphaned processes"
    rb = ReplayBuffer.create_from_path(store, mode="r")
    assert rb.n_episodes == 1 and len(rb.get_episode(0)["action"]) > 3


def test_sigkill_of_the_script_leaves_no_device_process_behind(tmp_path):
    store = tmp_path / "demos.zarr"
    proc = subprocess.Popen(_demo_cmd(tmp_path, [[0.3, "c"]], store), cwd=REPO, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:
            if "episode 0: recording" in line:
                break
        children = _children_of(proc.pid)
        assert len(children) >= 3
        proc.kill()
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert _wait_for(lambda: not any(_alive(c) for c in children), 15.0), "orphaned processes"


@pytest.mark.parametrize("script", ["demo_real.py", "eval_real.py"])
def test_scripts_have_help(script):
    proc = subprocess.run([sys.executable, script, "--help"], cwd=REPO, env=ENV,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "robot" in proc.stdout


# Trains a tiny policy first: ~30 s on an idle 2-core machine (~70 s under load), so it stays
# in the default run: it is the one test of the whole real stack from demos to a rollout.
def test_eval_real_on_sim_runs_one_labelled_trial_from_a_trained_checkpoint(demo_store, tmp_path):
    """train.py on the demo_real store (unchanged), then eval_real.py robot=sim for one trial."""
    run = tmp_path / "train"
    train = subprocess.run(
        [sys.executable, "train.py", "--config-name=train_diffusion_unet_image",
         "task=chicken_real_image", f"task.dataset_path={demo_store[0]}", f"hydra.run.dir={run}",
         "~task.shape_meta.obs.left_rgb", "~task.shape_meta.obs.right_rgb",
         "task.image_shape=[3,64,64]", "policy.crop_shape=[16,16]", "policy.down_dims=[16,32]",
         "policy.diffusion_step_embed_dim=16", "policy.num_inference_steps=4",
         "dataloader.batch_size=16", "val_dataloader.batch_size=16", "dataloader.num_workers=0",
         "val_dataloader.num_workers=0", "task.dataset.val_ratio=0.0",
         "training.lr_warmup_steps=2", "training.checkpoint_every=1", "training.progress=false",
         "training.rollout_every=0", "training.num_epochs=1"],
        cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
    assert train.returncode == 0, train.stderr[-4000:]
    ckpt = run / "checkpoints" / "latest.ckpt"
    (tmp_path / "keys.json").write_text(json.dumps([[0.2, "c"], [0.5, "3"]]))  # one_leg_only
    out = tmp_path / "eval"
    # An untrained policy wanders: the arm now collides with the shackle's frame, and a blocked arm
    # protective-stops (an aborted trial, not the labelled one this test is about). A workspace box
    # around home, above the bird and away from the shackle, keeps every target harmless.
    box = ["+cell.sim_hardware.cell.workspace_low_m=[0.45,-0.2,0.2]",
           "+cell.sim_hardware.cell.workspace_high_m=[0.8,0.2,0.45]"]
    proc = subprocess.run(
        [sys.executable, "eval_real.py", *SIM_ARGS, *box, f"checkpoint={ckpt}", "n_trials=1",
         "max_pick_time_s=2.0", "settle_s=0.3", "keyboard.kind=script",
         f"keyboard.script={tmp_path / 'keys.json'}", f"hydra.run.dir={out}"],
        cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    rows = [json.loads(x) for x in (out / "trials.jsonl").read_text().splitlines()]
    assert len(rows) == 1
    r = rows[0]
    # the operator's label; where it is not, the faults and the status lines (stderr) say why
    assert r["failure_reason"] == "one_leg_only", (r["faults"], proc.stderr[-3000:])
    assert r["success"] is False
    assert r["label_source"] == "operator" and r["robot"] == "sim" and r["n_pick_steps"] > 0
    t = r["timing"]  # timed execution: its gaps and latencies are logged per trial
    assert t["n_chunks"] >= 1 and t["inference_p50_s"] > 0 and t["obs_to_action_p50_s"] > 0
    assert t["max_gap_periods"] >= 0 and r["max_target_gap_s"] is not None
    assert "Table I" in proc.stdout and "one_leg_only" in proc.stdout
    if r["sim_info"]["realtime_slip_s"] > 0.5:  # a busy host: the operator is told
        assert "behind the wall clock" in proc.stderr  # the status lines
    assert (out / "table_i.txt").exists() and (out / "results.json").exists()
    video = out / "videos" / "trial000_eye_in_hand_rgb.mp4"
    assert video.exists() and video.stat().st_size > 0


def test_eval_real_prompt_ends_when_the_key_script_runs_out():
    """A key script is a finite input: a prompt it can no longer answer stops, never hangs."""
    from diffusion_policy.scripts import eval_real
    from diffusion_policy.env.real.keyboard import Command, ScriptedKeys
    from diffusion_policy.env.real.session import StatusLine

    def start(e):
        return e.command is Command.START

    keys = ScriptedKeys([(0.0, "3"), (0.1, "c")]).start()
    pending: list = []
    assert eval_real._wait_key(keys, StatusLine(), start, "start?", pending).command is Command.START
    t0 = time.monotonic()
    assert eval_real._wait_key(keys, StatusLine(), start, "start?", pending) is None
    assert time.monotonic() - t0 < 1.0
    assert [e.label for e in pending] == ["one_leg_only"]  # a label typed ahead is kept


def test_eval_real_waits_for_the_operator_to_home_or_recover_before_a_trial():
    """An arm that is not ready is never started on: the prompt says why, h homes, r recovers,
    q quits; nothing is done without a key."""
    from diffusion_policy.env.real.keyboard import ScriptedKeys
    from diffusion_policy.env.real.real_cell import CellNotReady
    from diffusion_policy.env.real.session import StatusLine
    from diffusion_policy.scripts import eval_real

    class Cell:
        def __init__(self, problem):
            self.problem, self.calls = problem, []

        def require_ready(self):
            if self.problem:
                raise CellNotReady(self.problem)

        def home(self):
            self.calls.append("home")
            self.problem = None
            return True, "homed"

        def recover(self):
            self.calls.append("recover")
            self.problem = None
            return True, "recovered: ok"

    Status = RecordingStatus
    for key, problem, call in (("h", "NEEDS HOME (orientation; off by 180 deg)", "home"),
                               ("r", "FAULT program_stopped -> ...", "recover")):
        cell, status = Cell(problem), Status()
        keys = ScriptedKeys([(0.3, key)]).start()
        assert eval_real.make_ready(cell, keys, status, [])
        assert cell.calls == [call] and any(problem in m for m in status.said)
    cell = Cell("NEEDS HOME (outside_workspace; off by 0 deg)")
    assert not eval_real.make_ready(cell, ScriptedKeys([(0.1, "q")]).start(), Status(), [])
    assert cell.calls == []  # quit: nothing moved
    cell = Cell("NEEDS HOME (orientation; off by 90 deg)")  # auto_recover never homes by itself
    assert not eval_real.make_ready(cell, ScriptedKeys([]).start(), Status(), [], auto_recover=True)
    assert cell.calls == []


def test_eval_real_protective_stop_aborts_the_trial_and_logs_it(tmp_path, sim_cell):
    """eval_real's trial: a protective stop mid-trial ends it at once, logged as aborted."""
    import threading

    from omegaconf import OmegaConf

    from diffusion_policy.scripts import eval_real
    from diffusion_policy.common.eval_report import read_jsonl
    from diffusion_policy.control.hybrid import HybridController
    from diffusion_policy.env.real.keyboard import ScriptedKeys
    from diffusion_policy.env.real.real_cell import FAULT_PROTECTIVE_STOP
    from diffusion_policy.env.real.session import StatusLine

    class Hover:  # a pick agent that never grasps
        def reset(self):
            pass

        def act(self, obs):
            return np.array([[*obs["robot_eef_pos"][-1], 0, 0]] * 4, dtype=np.float64)

    cfg = OmegaConf.create(dict(video=False, exemplar="chi_1", label="operator", robot="sim"))
    log = eval_real.JsonlLog(tmp_path / "trials.jsonl")
    sim_cell.abort_on_faults = {FAULT_PROTECTIVE_STOP}
    try:
        ctrl = HybridController(sim_cell, max_pick_time_s=20.0, settle_s=0.2)
        threading.Timer(2.0, sim_cell.sim.collide).start()
        t0 = time.monotonic()
        row, aborted = eval_real.run_trial(sim_cell, ctrl, Hover(), cfg, 0, ScriptedKeys([]),
                                           StatusLine(), [], "hover", "none.ckpt", tmp_path)
        assert time.monotonic() - t0 < 15  # ended by the stop, not by the 20 s pick budget
        log.append(row)
    finally:
        log.close()
        sim_cell.abort_on_faults = set()
        ok, line = sim_cell.recover(timeout_s=15)
        assert ok, line
    assert aborted is not None and FAULT_PROTECTIVE_STOP in aborted.faults
    (logged,) = read_jsonl(tmp_path / "trials.jsonl")
    assert logged["success"] is False and logged["failure_reason"] == "aborted"
    assert FAULT_PROTECTIVE_STOP in logged["faults"] and logged["flagged"]


# ------------------------------------------------------------------------------------------------
# RealSense camera process against a fake of the pyrealsense2 binding
# ------------------------------------------------------------------------------------------------

@pytest.fixture
def fake_realsense(monkeypatch):
    """Put the pyrealsense2 test fake first on sys.path (spawned camera processes inherit it)."""
    fakes = str(REPO / "tests" / "fakes")
    monkeypatch.syspath_prepend(fakes)
    monkeypatch.setenv("FAKE_RS_SERIALS", "111,222")
    monkeypatch.delitem(sys.modules, "pyrealsense2", raising=False)
    yield


def test_realsense_process_streams_resized_global_time_frames_and_writes_full_res_video(
        fake_realsense, tmp_path):
    from diffusion_policy.env.real.realsense import (CameraConfig, CameraProcess,
                                                     RealSenseSource, list_realsense_serials)

    assert list_realsense_serials() == ["111", "222"]
    cfg = CameraConfig(key="left_rgb", serial="222", obs_hw=(64, 64))
    cam = CameraProcess(cfg, RealSenseSource(cfg)).start()
    try:
        video = tmp_path / "left.mp4"
        cam.start_video(str(video))

        def has_20_frames():
            try:
                return len(cam.ring.get_last_k(20)["rgb"]) == 20
            except Exception:  # noqa: BLE001 - fewer frames than asked for
                return False

        time.sleep(1.0)  # ~30 frames at 30 Hz; a loaded machine may need longer
        assert _wait_for(has_20_frames, 10.0)
        cam.stop_video()
        f = cam.ring.get_last_k(20)
        assert f["rgb"].shape == (20, 64, 64, 3) and f["rgb"].dtype == np.uint8
        assert abs(time.monotonic() - f["timestamp"][-1]) < 0.5  # host clock (global time)
        assert np.median(np.diff(f["timestamp"])) == pytest.approx(1 / 30, abs=0.01)
        assert not cam.health()["stale"]
    finally:
        cam.stop()
    assert _wait_for(video.exists, 5.0)
    import imageio.v3 as iio
    assert iio.improps(video).shape[1:3] == (480, 640)  # full resolution


def test_realsense_dropped_frames_and_stalls_are_detected(fake_realsense, monkeypatch):
    from diffusion_policy.env.real.realsense import CameraConfig, CameraProcess, RealSenseSource

    monkeypatch.setenv("FAKE_RS_DROP_EVERY", "5")
    cfg = CameraConfig(key="right_rgb", serial="111", obs_hw=(32, 32))
    cam = CameraProcess(cfg, RealSenseSource(cfg)).start()
    try:
        time.sleep(1.0)
        assert cam.health()["dropped"] > 0
        os.kill(cam.process.pid, signal.SIGSTOP)  # the camera process freezes
        try:
            assert _wait_for(lambda: cam.health()["stale"], 3.0)
        finally:
            os.kill(cam.process.pid, signal.SIGCONT)
    finally:
        cam.stop()


def test_realsense_missing_serial_is_one_clear_error(fake_realsense):
    from diffusion_policy.env.real.realsense import CameraConfig, CameraProcess, RealSenseSource

    cfg = CameraConfig(key="left_rgb", serial="999")
    with pytest.raises(RuntimeError, match="RealSense 999 not found"):
        CameraProcess(cfg, RealSenseSource(cfg)).start(timeout_s=20)


def test_demo_recording_flags_the_episode_when_the_jaw_link_is_lost_and_keeps_earlier_ones(
        sim_cell, tmp_path):
    """demo_real's recording loop in-process: the cable is pulled during the second episode."""
    import threading

    from omegaconf import OmegaConf

    from diffusion_policy.scripts import demo_real
    from diffusion_policy.common.replay_buffer import ReplayBuffer
    from diffusion_policy.env.real.keyboard import ScriptedKeys
    from diffusion_policy.env.real.real_cell import FAULT_SERIAL_LINK
    from diffusion_policy.env.real.spacemouse import ScriptedTeleop
    from diffusion_policy.env.real.session import StatusLine

    status = RecordingStatus()
    pulled = {}

    def pull_during_second_episode():
        assert _wait_for(lambda: any("episode 1: recording" in m for m in status.said), 60)
        time.sleep(1.0)
        pulled["t"] = time.monotonic()
        sim_cell.sim.pull_jaw_cable()

    rb = ReplayBuffer.create_empty_zarr(tmp_path / "demos.zarr")
    keys = ScriptedKeys([(0.2, "c"), (3.0, "s"), (3.2, "c"), (40.0, "q")])
    cfg = OmegaConf.create(dict(exemplar="chi_1", operator="tester", robot="sim",
                                max_episodes=2, cell=dict(control_hz=10.0)))
    sim_cell.reset(seed=0)
    saboteur = threading.Thread(target=pull_during_second_episode, daemon=True)
    saboteur.start()
    try:
        with ScriptedTeleop(TELEOP) as teleop:
            keys.start()
            saved = demo_real.record_session(sim_cell, teleop, keys, rb, cfg, status)
    finally:
        sim_cell.sim.plug_jaw_cable()
        saboteur.join(5)
    assert saved == 2 and rb.n_episodes == 2
    first, second = rb.episode_meta(0), rb.episode_meta(1)
    assert FAULT_SERIAL_LINK not in first["faults"]
    assert second["flagged"] and FAULT_SERIAL_LINK in second["faults"]
    ep0, ep1 = rb.get_episode(0), rb.get_episode(1)
    assert len(ep0["action"]) > 3 and np.all(ep0["timestamp"] < pulled["t"])  # intact
    assert len(ep1["action"]) > 3 and ep1["timestamp"][-1] < pulled["t"] + 2.0  # cut at the fault
    assert _wait_for(lambda: sim_cell.jaws.state().link_ok, 5.0)
    from diffusion_policy.env.real.real_cell import FAULT_JAW_WATCHDOG
    # back on the cable, the board reports that its watchdog took over while the link was down
    assert _wait_for(lambda: FAULT_JAW_WATCHDOG in sim_cell.faults(), 5.0)


def test_demo_recording_flags_a_stopped_robot_program_holds_the_arm_and_r_recovers(
        sim_cell, tmp_path):
    """Someone stops the arm's program on the pendant mid-episode: the episode is cut there and
    flagged (not a frozen arm recorded as a demo), the SpaceMouse does not move the arm while the
    fault is latched, and the operator's r recovers it for the next episode."""
    import threading

    from omegaconf import OmegaConf

    from diffusion_policy.common.replay_buffer import ReplayBuffer
    from diffusion_policy.env.real.keyboard import ScriptedKeys
    from diffusion_policy.env.real.session import StatusLine
    from diffusion_policy.env.real.spacemouse import ScriptedTeleop
    from diffusion_policy.scripts import demo_real

    status = RecordingStatus()
    held = {}

    def stop_program_during_first_episode():
        assert _wait_for(lambda: any("episode 0: recording" in m for m in status.said), 60)
        time.sleep(1.0)
        sim_cell.sim.stop_program()
        assert _wait_for(lambda: "program_stopped" in sim_cell.faults(), 5)
        time.sleep(0.5)  # the arm brakes to a stop
        p0 = sim_cell.get_obs(1)["robot_eef_pos"][-1].copy()
        time.sleep(1.0)  # the teleop script keeps pushing
        held["moved_m"] = float(np.linalg.norm(sim_cell.get_obs(1)["robot_eef_pos"][-1] - p0))

    rb = ReplayBuffer.create_empty_zarr(tmp_path / "demos.zarr")
    # the second episode records 4 s: a loaded machine may take a second or two to recover
    keys = ScriptedKeys([(0.2, "c"), (5.0, "r"), (7.0, "c"), (11.0, "s"), (40.0, "q")])
    cfg = OmegaConf.create(dict(exemplar="chi_1", operator="tester", robot="sim",
                                max_episodes=2, cell=dict(control_hz=10.0)))
    sim_cell.reset(seed=0)
    saboteur = threading.Thread(target=stop_program_during_first_episode, daemon=True)
    saboteur.start()
    with ScriptedTeleop(TELEOP) as teleop:
        keys.start()
        saved = demo_real.record_session(sim_cell, teleop, keys, rb, cfg, status)
    saboteur.join(5)
    assert saved == 2 and rb.n_episodes == 2
    first, second = rb.episode_meta(0), rb.episode_meta(1)
    assert first["flagged"] and "program_stopped" in first["faults"]
    assert not second["flagged"], second["faults"]
    assert held["moved_m"] < 3e-3  # nothing moved while latched (the teleop pushes 5 cm in 1 s)
    assert any("ROBOT FAULT program_stopped" in t for t in status.shown)  # the on-screen line
    assert any(m.startswith("recovered") for m in status.said)
    assert np.ptp(rb.get_episode(1)["robot_eef_pos"][:, 1]) > 0.005  # teleop works again


def _checked_l_path():
    """A rest-to-rest L (0.2 m along -y, then 0.15 m along -x) at up to 0.8 m/s, timed by the
    rehang's planner, sampled every 20 ms as the real cell hands a rehang over."""
    from diffusion_policy.control.trajectory import MotionLimits, plan_move

    corner = np.array([0.55, -0.2, 0.45])
    move = plan_move(np.array([START, corner, [0.40, -0.2, 0.45]]), MotionLimits(0.8, 2.0))
    t = np.arange(0.02, move.duration_s + 0.02, 0.02)
    return t, move.at(t), corner, move.duration_s


class ServoClock:
    """The controller's clock advanced exactly one servo period per cycle, so that a timing test
    measures the controller and not how busy the machine running it is."""

    def __init__(self, monkeypatch):
        from diffusion_policy.env.real import ur10e_controller

        self.t = time.monotonic()
        monkeypatch.setattr(ur10e_controller, "now_s", lambda: self.t)

    def run(self, loop, n, cmds=None):
        out = []
        for i in range(n):
            loop.cycle(cmds if (cmds is not None and i == 0) else KEEPALIVE)
            out.append(loop.limiter.pos.copy())
            self.t += loop.cfg.dt_s
        return np.array(out)


def test_a_checked_path_is_played_at_its_own_speed_and_keeps_its_corner(loop_factory, monkeypatch):
    """The rehang's samples (``CMD_SCHEDULE_PATH``) are followed at the path's 0.8 m/s and pass
    within millimetres of its corner, on time. The same samples as ordinary targets are held to
    the 0.3 m/s cap and their 0.4 s smoothing window cuts the corner by centimetres (at the
    shackle, into the slot's prongs). Played out, the ordinary cap is back."""
    from diffusion_policy.env.real.ur10e_controller import CMD_SCHEDULE_PATH

    t, pts, corner, duration = _checked_l_path()
    runs = {}
    for code in (CMD_SCHEDULE_PATH, CMD_SCHEDULE):
        loop, robot = loop_factory(path_max_speed_mps=1.0, path_max_accel_mps2=4.0)
        clock = ServoClock(monkeypatch)
        t0 = clock.t + 0.05
        n = int((duration + 1.6) / 0.004)
        path = clock.run(loop, n, _cmds(*[(code, p, t0 + ti) for p, ti in zip(pts, t)]))
        speed = np.linalg.norm(np.diff(path, axis=0), axis=1) / loop.cfg.dt_s
        arrived = int(np.argmax(np.linalg.norm(path - pts[-1], axis=1) < 2e-3))
        runs[code] = dict(speed=speed.max(), corner=np.linalg.norm(path - corner, axis=1).min(),
                          end=np.linalg.norm(path[-1] - pts[-1]), arrived_cycle=arrived)
        assert not robot.protective_stopped
        if code == CMD_SCHEDULE_PATH:
            assert loop.n_path_waypoints == len(pts)
            assert loop.path_until_s is None  # played out: the ordinary envelope again
            assert loop.limiter.v_max == loop.cfg.max_speed_mps
    path_run, plain = runs[CMD_SCHEDULE_PATH], runs[CMD_SCHEDULE]
    own = (np.linalg.norm(np.diff(pts, axis=0), axis=1) / 0.02).max()  # the path's own peak
    assert own > 0.5 and 0.95 * own < path_run["speed"] <= loop.cfg.path_speed_mps + 1e-9
    assert plain["speed"] <= loop.cfg.max_speed_mps + 1e-9
    assert path_run["corner"] < 0.005 < 0.02 < plain["corner"]
    assert path_run["end"] < 1e-3
    # cycles are 4 ms of servo time: the path arrives on its plan's time, the capped one later
    assert path_run["arrived_cycle"] * 0.004 < duration + 0.05
    assert plain["arrived_cycle"] > path_run["arrived_cycle"] + 0.1 / 0.004


def test_an_ordinary_target_or_a_hold_ends_a_checked_path(loop_factory, monkeypatch):
    """A policy's (or a teleoperator's) target arriving during a checked path, or a hold, puts the
    ordinary cap back at once: the arm brakes to 0.3 m/s within the acceleration limit instead of
    carrying the path's speed on."""
    from diffusion_policy.env.real.ur10e_controller import CMD_SCHEDULE_PATH

    t, pts, corner, duration = _checked_l_path()
    for interrupt in ((CMD_SCHEDULE, [0.7, 0.2, 0.5]), (CMD_HOLD, [0, 0, 0])):
        loop, _ = loop_factory(path_max_speed_mps=1.0, path_max_accel_mps2=4.0)
        clock = ServoClock(monkeypatch)
        t0 = clock.t + 0.05
        first = clock.run(loop, 100, _cmds(*[(CMD_SCHEDULE_PATH, p, t0 + ti)
                                             for p, ti in zip(pts, t)]))
        assert loop.path_until_s is not None
        assert np.linalg.norm(first[-1] - first[-2]) / loop.cfg.dt_s > 0.4  # at the path's speed
        code, pos = interrupt
        after = clock.run(loop, 300, _cmds((code, pos, clock.t + 1.0)))
        assert loop.path_until_s is None and loop.limiter.v_max == loop.cfg.max_speed_mps
        speed = np.linalg.norm(np.diff(after, axis=0), axis=1) / loop.cfg.dt_s
        brake = int(np.ceil(0.8 / (loop.cfg.max_accel_mps2 * loop.cfg.dt_s))) + 2
        assert speed[brake:].max() <= loop.cfg.max_speed_mps + 1e-6, interrupt[0]
    with pytest.raises(ValueError, match="path_blend_window_s"):
        RobotConfig(path_blend_window_s=-0.1).validate()
    with pytest.raises(ValueError, match="path_max_speed_mps"):
        RobotConfig(path_max_speed_mps=0.0).validate()


def test_a_checked_path_keeps_the_ordinary_caps_unless_they_are_raised(loop_factory, monkeypatch):
    """By default a checked path is played under ``max_speed_mps`` like everything else (a first
    contact at 0.05 m/s stays at 0.05), only with its own short smoothing window, so it still
    keeps its corner; the faster envelope is an explicit setting."""
    from diffusion_policy.env.real.ur10e_controller import CMD_SCHEDULE_PATH

    t, pts, corner, _ = _checked_l_path()
    loop, robot = loop_factory(max_speed_mps=0.05)
    assert loop.cfg.path_speed_mps == 0.05 and loop.cfg.path_accel_mps2 == loop.cfg.max_accel_mps2
    clock = ServoClock(monkeypatch)
    path = clock.run(loop, 3000, _cmds(*[(CMD_SCHEDULE_PATH, p, clock.t + 0.05 + ti)
                                         for p, ti in zip(pts, t)]))
    speed = np.linalg.norm(np.diff(path, axis=0), axis=1) / loop.cfg.dt_s
    assert speed.max() <= 0.05 + 1e-9
    assert np.linalg.norm(path - corner, axis=1).min() < 0.005
    assert not robot.protective_stopped


def test_a_path_faster_than_the_cap_is_stretched_whole_with_its_jaw_times():
    """``RealCell.exec_path`` under a path cap below the plan's speed: every sample time is
    stretched by one factor from now, so the path's shape and its jaw commands keep their
    places along it; a path within the cap is left as it is."""
    from diffusion_policy.env.real.real_cell import fit_path_to_cap

    t, pts, _, _ = _checked_l_path()
    now = 100.0
    ts = now + t
    same, k1 = fit_path_to_cap(ts, pts, 5.0, now)
    assert k1 == 1.0 and np.array_equal(same, ts)
    slow, k = fit_path_to_cap(ts, pts, 0.05, now)
    v = np.linalg.norm(np.diff(pts, axis=0), axis=1) / np.diff(slow)
    assert k > 5 and v.max() <= 0.05 + 1e-9
    assert np.allclose((slow - now) / (ts - now), k)  # one factor: jaws stay where they were
