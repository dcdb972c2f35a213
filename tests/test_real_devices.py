"""Real-cell devices against faithful fakes: the jaw driver talking to the fake board over a real
pty (handshake, acks, retries, watchdog, cable pulls, reconnects), the SpaceMouse mapping under the
real pyspacemouse device class over a fake HID object, and the keyboard reader on a real pty."""
from __future__ import annotations

import os
import re
import threading
import time

import numpy as np
import pytest

from diffusion_policy.env.real.fake_arduino import FakeArduino
from diffusion_policy.env.real.jaws import (JawDevice, JawError, JawFault, SerialJaws, find_port)

pytestmark = pytest.mark.realtime  # wall-clock deadlines: `make test` runs these alone (pytest.ini)

FAST = dict(ack_timeout_s=0.05, retries=2, heartbeat_s=0.05, link_timeout_s=0.3, reconnect_s=0.05)


@pytest.fixture
def fake():
    with FakeArduino(watchdog_ms=200) as board:
        yield board


@pytest.fixture
def jaws(fake):
    with SerialJaws(fake.port, **FAST) as driver:
        yield driver


def _wait(predicate, timeout_s=2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


# ---- jaws: normal operation -------------------------------------------------------------------

def test_handshake_reads_banner_and_boot_state(jaws):
    assert isinstance(jaws, JawDevice)
    assert jaws.banner == {"fw": "1.0.0", "proto": "1", "safe": "HOLD", "wd_ms": "200"}
    st = jaws.state()
    assert st.link_ok and st.mode == "BOOT" and st.jaws == (0, 0) and st.faults == JawFault.NONE


def test_set_is_acknowledged_and_applied_state_read_back(fake, jaws):
    t0 = time.monotonic()
    assert jaws.set(1, 0) is True
    assert time.monotonic() - t0 < jaws.command_timeout_s + 0.05
    st = jaws.state()
    assert st.jaws == (1, 0) and st.commanded == (1, 0) and st.mode == "RUN"
    assert st.t_s >= t0
    assert fake.valves() == (1, 0)
    np.testing.assert_array_equal(st.as_obs(), np.array([1, 0], dtype=np.float32))
    assert jaws.set(True, True) and fake.valves() == (1, 1)
    n_sent = len(fake.received)
    assert jaws.set(1, 1)  # repeating the applied state sends no command
    assert not any(line.startswith("J") for line in list(fake.received)[n_sent:])
    with pytest.raises(ValueError, match="use 0"):
        jaws.set(2, 0)


def test_heartbeat_keeps_the_watchdog_fed(fake, jaws):
    assert jaws.set(0, 1)
    time.sleep(0.6)  # three watchdog periods without a jaw command
    assert fake.mode == "RUN" and fake.trips == 0
    assert sum(line.startswith("H ") for line in fake.received) >= 5
    assert jaws.state().faults == JawFault.NONE


def test_lost_ack_is_retried_with_the_same_seq(fake, jaws):
    fake.drop_replies(1, "OK")
    assert jaws.set(1, 1) is True
    sent = [line for line in fake.received if line.startswith("J ")]
    assert len(sent) == 2 and sent[0] == sent[1]  # the retry repeats the seq: idempotent
    assert jaws.state().faults == JawFault.NONE


def test_late_ack_matches_its_retry(fake, jaws):
    fake.reply_delay_s = 0.08  # every reply arrives after the 50 ms ack timeout
    assert jaws.set(1, 1) is True  # the retry reuses the seq, so the late OK still counts
    sent = [line for line in fake.received if line.startswith("J ")]
    assert len(sent) >= 2 and len(set(sent)) == 1
    fake.reply_delay_s = 0.0


def test_ack_timeout_is_bounded_and_flagged(fake, jaws):
    fake.drop_replies(3, "OK")  # the first try and both retries go unanswered
    t0 = time.monotonic()
    assert jaws.set(1, 0) is False
    elapsed = time.monotonic() - t0
    assert elapsed < jaws.command_timeout_s + 0.1, elapsed
    assert _wait(lambda: JawFault.ACK_TIMEOUT in jaws.state().faults)
    assert fake.valves() == (1, 0)  # the board did act; only its acks were lost
    assert jaws.state().link_ok  # heartbeats still answered
    jaws.clear_faults()
    assert jaws.state().faults == JawFault.NONE


def test_set_without_wait_returns_at_once(fake, jaws):
    t0 = time.monotonic()
    assert jaws.set(1, 1, wait=False) is True
    assert time.monotonic() - t0 < jaws.ack_timeout_s / 2
    assert _wait(lambda: jaws.state().jaws == (1, 1)) and fake.valves() == (1, 1)
    for i in range(400):  # a long session of fire-and-forget commands keeps no backlog
        jaws.set(i % 2, 0, wait=False)
        time.sleep(0.0005)
    assert len(jaws._done) <= 256
    assert jaws.set(1, 0) and _wait(lambda: fake.valves() == (1, 0))


def test_garbage_from_the_board_is_flagged_not_fatal(fake, jaws):
    fake._write(b"\xffnoise\nOK x y z\n")
    assert _wait(lambda: JawFault.PROTOCOL_ERROR in jaws.state().faults)
    assert jaws.set(1, 0) and jaws.state().link_ok


# ---- jaws: faults ------------------------------------------------------------------------------

def test_link_lost_mid_episode_holds_jaws_and_is_flagged(fake, jaws):
    assert jaws.set(1, 1)
    fake.pull_cable()  # the board stays powered, nothing gets through
    assert _wait(lambda: not jaws.state().link_ok, 1.0)
    assert JawFault.LINK_LOST in jaws.state().faults
    assert _wait(lambda: fake.mode == "SAFE", 1.0)
    assert fake.valves() == (1, 1)  # HOLD: the carcass is not dropped
    t0 = time.monotonic()
    assert jaws.set(0, 0) is False  # refused at once while the link is down
    assert time.monotonic() - t0 < jaws.ack_timeout_s / 2
    assert fake.valves() == (1, 1)
    st = jaws.state()
    assert st.jaws == (1, 1)  # the last report stays readable during the outage

    fake.plug_cable()
    assert _wait(lambda: jaws.state().link_ok, 2.0)
    st = jaws.state()
    assert st.mode == "SAFE" and st.trips == 1 and st.jaws == (1, 1)
    assert JawFault.WATCHDOG in st.faults and JawFault.LINK_LOST in st.faults
    assert jaws.set(1, 0) and jaws.state().mode == "RUN"  # an explicit command resumes


def test_port_vanishing_reconnects_through_the_same_path(tmp_path):
    link = tmp_path / "ttyJAWS"
    with FakeArduino(watchdog_ms=200, link_path=link) as fake, \
            SerialJaws(str(link), **FAST) as jaws:
        assert jaws.set(0, 1)
        fake.pull_cable(close=True)  # like a USB device disappearing: reads fail
        assert _wait(lambda: not jaws.state().link_ok, 1.0)
        fake.plug_cable()  # a new pty behind the same link
        assert _wait(lambda: jaws.state().link_ok, 2.0)
        assert jaws.set(1, 1) and fake.valves() == (1, 1)
        assert JawFault.LINK_LOST in jaws.state().faults


def test_open_safe_state_is_reported_after_reconnect():
    with FakeArduino(safe_state="OPEN", watchdog_ms=100) as fake, \
            SerialJaws(fake.port, **FAST) as jaws:
        assert jaws.banner["safe"] == "OPEN"
        assert jaws.set(1, 1)
        fake.pull_cable()
        assert _wait(lambda: fake.mode == "SAFE", 1.0) and fake.valves() == (0, 0)
        fake.plug_cable()
        assert _wait(lambda: jaws.state().link_ok and jaws.state().jaws == (0, 0), 2.0)
        assert JawFault.WATCHDOG in jaws.state().faults


def test_board_reset_is_flagged(fake, jaws):
    assert jaws.set(1, 1)
    fake.reboot()
    assert _wait(lambda: JawFault.REBOOTED in jaws.state().faults)
    assert _wait(lambda: jaws.state().jaws == (0, 0) and jaws.state().mode == "BOOT")


def test_a_stuck_port_never_blocks_state_or_set(fake, jaws):
    ser = jaws._serial
    real_write = ser.write
    in_write = threading.Event()

    def stuck_write(data):  # a USB write that hangs for half a second
        in_write.set()
        time.sleep(0.5)
        return real_write(data)

    ser.write = stuck_write
    try:
        assert jaws.set(1, 0, wait=False)
        assert in_write.wait(1.0)
        t0 = time.monotonic()
        jaws.state()
        assert time.monotonic() - t0 < 0.2  # not the 0.5 s the I/O thread is stuck for
        t0 = time.monotonic()
        jaws.set(0, 1)  # waits for an ack that cannot come yet: bounded
        assert time.monotonic() - t0 < jaws.command_timeout_s + 0.15
    finally:
        ser.write = real_write


def test_fake_board_as_a_subprocess(tmp_path):
    import signal
    import subprocess
    import sys

    link = tmp_path / "ttyJAWS"
    proc = subprocess.Popen([sys.executable, "-m", "diffusion_policy.env.real.fake_arduino",
                             "--link", str(link), "--watchdog-ms", "300"],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == str(link)
        with SerialJaws(str(link), **FAST) as jaws:
            assert jaws.banner["wd_ms"] == "300"
            assert jaws.set(1, 0) and jaws.state().jaws == (1, 0)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    assert not link.exists()


def test_fake_board_in_its_own_process_with_hooks(tmp_path):
    from diffusion_policy.env.real.fake_arduino import FakeArduinoProcess

    with FakeArduinoProcess(watchdog_ms=200, link_path=tmp_path / "ttyJAWS") as fake, \
            SerialJaws(fake.port, **FAST) as jaws:
        assert jaws.set(1, 0)
        assert _wait(lambda: fake.valves() == (1, 0) and fake.mode == "RUN")
        fake.pull_cable()
        assert _wait(lambda: fake.mode == "SAFE" and not jaws.state().link_ok)
        assert fake.valves() == (1, 0) and fake.trips == 1
        fake.plug_cable()
        assert _wait(lambda: jaws.state().link_ok)
        assert JawFault.WATCHDOG in jaws.state().faults
    assert not (tmp_path / "ttyJAWS").exists()


def test_fake_board_process_dies_with_a_killed_parent():
    import signal
    import subprocess
    import sys

    code = ("from diffusion_policy.env.real.fake_arduino import FakeArduinoProcess\n"
            "import time\n"
            "f = FakeArduinoProcess().start()\n"
            "print(f._proc.pid, flush=True)\n"
            "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    parent.send_signal(signal.SIGKILL)
    parent.wait(10)

    def gone():
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            return True
        try:  # reaped by init soon; a zombie counts as gone
            with open(f"/proc/{child}/stat") as f:
                return f.read().split()[2] == "Z"
        except FileNotFoundError:
            return True

    assert _wait(gone, 5.0)


# ---- jaws: set-up errors -----------------------------------------------------------------------

def test_1200_baud_is_refused():
    with pytest.raises(ValueError, match="bootloader"):
        SerialJaws("/dev/null", baudrate=1200)


def test_silent_port_fails_handshake_with_a_clear_error():
    master, slave = os.openpty()
    try:
        t0 = time.monotonic()
        with pytest.raises(JawError, match="did not answer the handshake"):
            SerialJaws(os.ttyname(slave), handshake_timeout_s=0.2).start()
        assert time.monotonic() - t0 < 1.0
    finally:
        os.close(master)
        os.close(slave)


def test_wrong_protocol_version_is_refused():
    import tty
    master, slave = os.openpty()
    tty.setraw(slave)
    stop = threading.Event()

    def board():
        while not stop.is_set():
            try:
                if b"V" in os.read(master, 64):
                    os.write(master, b"JAWS fw=9.0.0 proto=2 safe=HOLD wd_ms=500\n")
            except OSError:
                return

    t = threading.Thread(target=board, daemon=True)
    t.start()
    try:
        with pytest.raises(JawError, match="re-flash"):
            SerialJaws(os.ttyname(slave), handshake_timeout_s=0.5).start()
    finally:
        stop.set()
        os.close(slave)
        os.close(master)


def test_find_port_matches_usb_ids(monkeypatch):
    from serial.tools import list_ports, list_ports_common

    def port(device, vid, pid, serial=None):
        info = list_ports_common.ListPortInfo(device, skip_link_detection=True)
        info.vid, info.pid, info.serial_number = vid, pid, serial
        return info

    ports = [port("/dev/ttyUSB0", 0x0403, 0x6001), port("/dev/ttyACM1", 0x2341, 0x1002, "B"),
             port("/dev/ttyACM0", 0x2341, 0x0069, "A")]
    monkeypatch.setattr(list_ports, "comports", lambda: ports)
    assert find_port() == "/dev/ttyACM0"
    assert find_port(serial_number="B") == "/dev/ttyACM1"
    with pytest.raises(JawError, match="2341:0069.*README"):
        find_port(serial_number="nope")


# ---- SpaceMouse ---------------------------------------------------------------------------------

class FakeHid:
    """Stands in for an easyhid device under the real pyspacemouse ``SpaceMouseDevice``: hands out
    queued raw HID input reports (SpaceMouse Compact layout), or nothing (non-blocking read).

    The reports are the USB HID frame the device itself sends (pyspacemouse's
    ``AxisConvention.HID``: +x right, +y toward the user, +z down; rotations about those axes):
    report 1 = translation X, Y, Z and report 2 = rotation Rx, Ry, Rz, each int16 little-endian,
    350 = full deflection; report 3 = buttons."""

    product_string, manufacturer_string = "SpaceMouse Compact", "3Dconnexion"
    release_number, serial_number = 0x0437, "TEST"
    vendor_id, product_id = 0x256F, 0xC635  # what pyspacemouse.open() matches devices.toml on

    def __init__(self):
        self.reports: list[bytes] = []
        self.lock = threading.Lock()
        self.fail = False
        self.closed = False

    def open(self):
        pass

    def close(self):
        self.closed = True

    def set_nonblocking(self, flag):
        pass

    def read(self, n):
        if self.fail:
            raise OSError("device unplugged")
        with self.lock:
            return self.reports.pop(0) if self.reports else b""

    def _push(self, report_id, values):
        raw = [int(round(v * 350)) & 0xFFFF for v in values]
        with self.lock:
            self.reports.append(bytes([report_id] + [b for r in raw for b in (r & 0xFF, r >> 8)]))

    def push_translation(self, x, y, z):  # raw HID axes in [-1, 1] (HID: +y toward user, +z down)
        self._push(1, (x, y, z))

    def push_rotation(self, rx, ry, rz):  # raw HID rotations in [-1, 1] (rz: twist of the cap)
        self._push(2, (rx, ry, rz))

    def push_buttons(self, left, right):
        with self.lock:
            self.reports.append(bytes([3, (left << 0) | (right << 1), 0, 0, 0, 0, 0]))


@pytest.fixture
def hid_mouse():
    import pyspacemouse
    from pyspacemouse import AxisConvention, SpaceMouseDevice, apply_axis_convention

    spec = apply_axis_convention(pyspacemouse.get_device_specs()["SpaceMouseCompact"],
                                 AxisConvention.HID_Z_UP)
    hid = FakeHid()
    device = SpaceMouseDevice(info=spec, device=hid)
    device.open()
    return hid, device


@pytest.fixture
def plugged_mouse(monkeypatch):
    """A FakeHid that pyspacemouse's own ``open()`` finds on the (faked) USB bus, so opening goes
    through the library's device lookup and its axis-convention code, as on the real cell."""
    import pyspacemouse.api

    hid = FakeHid()

    class Bus:  # easyhid.Enumeration: the one piece that needs libhidapi and a device
        def __init__(self, *args, **kwargs):
            pass

        def find(self, *args, **kwargs):
            return [hid]

    monkeypatch.setattr(pyspacemouse.api, "Enumeration", Bus)
    return hid


def _demo_teleop_cfg(**overrides):
    from omegaconf import OmegaConf

    from diffusion_policy import CONFIG_DIR

    cfg = OmegaConf.load(os.path.join(CONFIG_DIR, "demo_real.yaml")).teleop
    for key, value in overrides.items():
        OmegaConf.update(cfg, key, value, merge=False)
    return cfg


def _settled(teleop, hid):
    """The command once every queued report has been read and decoded: each poll publishes a
    command, so one stamped after the queue emptied saw the last report."""
    assert _wait(lambda: not hid.reports)
    t_empty = time.monotonic()
    assert _wait(lambda: teleop.get().t_s > t_empty)
    return teleop.get()


def test_spacemouse_default_axes_from_config_through_pyspacemouse(plugged_mouse):
    """Raw HID reports for physical pushes, decoded by pyspacemouse as opened on the cell, mapped
    by demo_real.yaml's default axes: the operator faces the robot along base -x."""
    from diffusion_policy.env.real.session import open_teleop
    from diffusion_policy.env.real.spacemouse import DEFAULT_AXES, SpaceMouseTeleop

    hid = plugged_mouse
    cfg = _demo_teleop_cfg()
    assert dict(cfg.axes) == DEFAULT_AXES  # the code's default is the config's
    teleop = open_teleop(cfg)
    assert isinstance(teleop, SpaceMouseTeleop)
    full = cfg.max_speed_mps
    with teleop:
        state = teleop.device.state
        # USB HID +y is toward the user: pushing the cap away sends negative Y.
        hid.push_translation(0.0, -1.0, 0.0)
        c = _settled(teleop, hid)
        assert state.y == pytest.approx(1.0)  # pyspacemouse HID_Z_UP: +y is away from the user
        np.testing.assert_allclose(c.v_xyz_mps, [-full, 0.0, 0.0], atol=1e-9)  # toward the robot
        hid.push_translation(1.0, 0.0, 0.0)  # right
        c = _settled(teleop, hid)
        assert state.x == pytest.approx(1.0)
        np.testing.assert_allclose(c.v_xyz_mps, [0.0, full, 0.0], atol=1e-9)
        hid.push_translation(0.0, 0.0, -1.0)  # USB HID +z is down: pulling the cap up is -Z
        c = _settled(teleop, hid)
        assert state.z == pytest.approx(1.0)  # HID_Z_UP: +z up
        np.testing.assert_allclose(c.v_xyz_mps, [0.0, 0.0, full], atol=1e-9)
        hid.push_translation(-0.5, 0.5, 0.0)  # half left and half toward the user, together
        c = _settled(teleop, hid)
        expected = (0.5 - cfg.deadzone) / (1 - cfg.deadzone) * full
        np.testing.assert_allclose(c.v_xyz_mps, [expected, -expected, 0.0], atol=1e-9)


def test_spacemouse_rotation_is_locked(plugged_mouse):
    """Twisting or tilting the cap never moves the arm, and does not disturb a push."""
    from diffusion_policy.env.real.session import open_teleop

    hid = plugged_mouse
    with open_teleop(_demo_teleop_cfg()) as teleop:
        state = teleop.device.state
        hid.push_rotation(0.0, 0.0, 1.0)  # a pure twist of the cap (about the vertical axis)
        c = _settled(teleop, hid)
        assert abs(state.yaw) == pytest.approx(1.0)  # the library did decode the twist
        np.testing.assert_array_equal(c.v_xyz_mps, 0.0)
        hid.push_rotation(1.0, -1.0, -1.0)  # tilts and the other twist, full deflection
        c = _settled(teleop, hid)
        assert abs(state.roll) == abs(state.pitch) == pytest.approx(1.0)
        np.testing.assert_array_equal(c.v_xyz_mps, 0.0)
        assert c.ok
        hid.push_translation(1.0, 0.0, 0.0)  # push right while still twisted
        c = _settled(teleop, hid)
        assert state.roll != 0.0
        np.testing.assert_allclose(c.v_xyz_mps, [0.0, 0.1, 0.0], atol=1e-9)

    with pytest.raises(SystemExit, match=r"teleop\.rotation='free': use locked"):
        open_teleop(_demo_teleop_cfg(rotation="free"))


def test_teleop_config_reaches_the_device(plugged_mouse):
    from diffusion_policy.env.real.session import open_teleop
    from diffusion_policy.env.real.spacemouse import TeleopError

    hid = plugged_mouse
    teleop = open_teleop(_demo_teleop_cfg(**{
        "axes": {"x": "+y", "y": "-x", "z": "+z"}, "max_speed_mps": 0.05, "deadzone": 0.2,
        "button_for_jaw": [1, 0], "poll_hz": 50, "device_name": "SpaceMouseCompact"}))
    assert teleop.device_name == "SpaceMouseCompact"
    assert teleop.poll_s == pytest.approx(0.02)
    assert teleop.mapping.deadzone == 0.2 and teleop.mapping.max_speed_mps == 0.05
    with teleop:
        hid.push_translation(0.0, -1.0, 0.0)  # away: base +x for an operator looking along +x
        np.testing.assert_allclose(_settled(teleop, hid).v_xyz_mps, [0.05, 0, 0], atol=1e-9)
        hid.push_translation(0.15, 0.0, 0.0)  # inside the wider deadzone
        np.testing.assert_array_equal(_settled(teleop, hid).v_xyz_mps, 0.0)
        hid.push_buttons(1, 0)  # the left button now toggles the right jaw
        assert _settled(teleop, hid).jaws == (0, 1)

    # settings only the device can check fail on start(), still naming the key
    with pytest.raises(TeleopError, match=r"teleop\.device_name='SpaceMouseNope': use one of "
                                          r".*SpaceMouseCompact"):
        open_teleop(_demo_teleop_cfg(device_name="SpaceMouseNope")).start()
    hid.closed = False
    with pytest.raises(TeleopError, match=r"teleop\.button_for_jaw=\[0, 2\]: the "
                                          r"SpaceMouseCompact has 2 buttons, give indices 0\.\.1"):
        open_teleop(_demo_teleop_cfg(button_for_jaw=[0, 2])).start()
    assert hid.closed  # the refused device was let go


@pytest.mark.parametrize("axes", [
    {"x": "-y", "y": "+x"},  # a base axis missing
    {"x": "-y", "y": "+x", "z": "+y"},  # a device axis twice
    {"x": "y", "y": "+x", "z": "+z"},  # no sign
    {"x": "-y", "y": "+x", "z": "+w"},  # not a device axis
    {"x": "-y", "y": "+x", "z": "+z", "w": "+x"},  # not a base axis
    {"x": "-y", "y": "+x", "z": 1},
    "x=-y",
])
def test_teleop_axes_are_validated_with_one_line(axes):
    from diffusion_policy.env.real.session import open_teleop
    from diffusion_policy.env.real.spacemouse import TeleopMapping

    with pytest.raises(ValueError, match=r"^teleop\.axes=.*: give each base axis x, y, z exactly "
                                         r"once as a sign and a device axis") as e:
        TeleopMapping(axes=axes)
    assert "\n" not in str(e.value)
    with pytest.raises(SystemExit, match=r"^error: teleop\.axes="):
        open_teleop(_demo_teleop_cfg(axes=axes))


def test_teleop_settings_are_validated():
    from diffusion_policy.env.real.session import open_teleop

    for key, value, message in [("deadzone", 1.0, r"teleop\.deadzone=1\.0: use a fraction"),
                                ("max_speed_mps", 0, r"teleop\.max_speed_mps=0\.0: give a "
                                                     r"positive speed"),
                                ("max_speed_mps", "fast", r"teleop\.max_speed_mps='fast': give a "
                                                          r"number"),
                                ("poll_hz", -5, r"teleop\.poll_hz=-5\.0: give a positive rate"),
                                ("button_for_jaw", [0], r"teleop\.button_for_jaw=\[0\]: give two "
                                                        r"button indices"),
                                ("button_for_jaw", 3, r"teleop\.button_for_jaw=3: give two")]:
        with pytest.raises(SystemExit, match=r"^error: " + message):
            open_teleop(_demo_teleop_cfg(**{key: value}))
    # a script gets the same checks, so a dry run catches a bad mapping before the real cell
    with pytest.raises(SystemExit, match=r"teleop\.axes="):
        open_teleop(_demo_teleop_cfg(device="script", script="t.json", axes={"x": "+x"}))


def test_spacemouse_deadzone_scale_and_axes(hid_mouse):
    from diffusion_policy.env.real.spacemouse import SpaceMouseTeleop, TeleopDevice, TeleopMapping

    hid, device = hid_mouse
    identity = {"x": "+x", "y": "+y", "z": "+z"}  # base = device frame: checks scaling alone
    teleop = SpaceMouseTeleop(TeleopMapping(deadzone=0.1, max_speed_mps=0.2, axes=identity),
                              device=device)
    assert isinstance(teleop, TeleopDevice)
    with teleop:
        hid.push_translation(0.05, 0.0, 0.0)  # inside the deadzone
        assert _wait(lambda: not hid.reports)
        time.sleep(0.02)
        np.testing.assert_allclose(teleop.get().v_xyz_mps, 0.0)
        hid.push_translation(0.55, -1.0, 1.0)  # HID: away from the user, pushed down
        assert _wait(lambda: abs(teleop.get().v_xyz_mps[0]) > 0)
        v = teleop.get().v_xyz_mps
        # (0.55 - 0.1) / 0.9 = 0.5 of full speed on x; z-up frame: +y away, -z down.
        np.testing.assert_allclose(v, [0.1, 0.2, -0.2], atol=1e-3)
        assert teleop.get().ok
    assert hid.closed


def test_spacemouse_rising_edge_toggles_one_jaw(hid_mouse):
    from diffusion_policy.env.real.spacemouse import SpaceMouseTeleop

    hid, device = hid_mouse
    with SpaceMouseTeleop(device=device) as teleop:
        assert teleop.get().jaws == (0, 0)
        for press in [(1, 0), (1, 0), (0, 0)]:  # left pressed, held, released
            hid.push_buttons(*press)
        assert _wait(lambda: not hid.reports)
        time.sleep(0.02)
        assert teleop.get().jaws == (1, 0)  # held does not toggle again
        hid.push_buttons(0, 1)
        hid.push_buttons(1, 1)
        hid.push_buttons(0, 0)
        assert _wait(lambda: teleop.get().jaws == (0, 1))
        teleop.reset((0, 0))
        assert teleop.get().jaws == (0, 0)


def test_spacemouse_read_failure_stops_motion(hid_mouse):
    from diffusion_policy.env.real.spacemouse import SpaceMouseTeleop

    hid, device = hid_mouse
    with SpaceMouseTeleop(device=device) as teleop:
        hid.push_translation(1.0, 0.0, 0.0)
        assert _wait(lambda: np.abs(teleop.get().v_xyz_mps).max() > 0)
        hid.fail = True
        assert _wait(lambda: not teleop.get().ok)
        np.testing.assert_array_equal(teleop.get().v_xyz_mps, 0.0)


def test_spacemouse_missing_device_names_the_fix(monkeypatch):
    import pyspacemouse

    from diffusion_policy.env.real.spacemouse import SpaceMouseTeleop, TeleopError

    def no_device(**kwargs):
        raise RuntimeError("No connected or supported devices found.")

    monkeypatch.setattr(pyspacemouse, "open", no_device)
    with pytest.raises(TeleopError, match="libhidapi"):
        SpaceMouseTeleop().start()


def test_scripted_teleop_replays_steps_and_toggles(tmp_path):
    import json

    from diffusion_policy.env.real.spacemouse import ScriptedTeleop, TeleopError

    now = [0.0]
    script = [(0.0, [0.1, 0, 0], [0, 0]), (0.5, [0, 0, -0.05], [1, 0]),
              (0.6, [0, 0, -0.05], [1, 0]),
              (0.7, [0, 0, 0], [0, 0]), (1.0, [0, 0, 0], [0, 1])]
    teleop = ScriptedTeleop(script, clock=lambda: now[0]).start()
    c = teleop.get()
    np.testing.assert_allclose(c.v_xyz_mps, [0.1, 0, 0])
    assert c.jaws == (0, 0)
    now[0] = 0.9  # the press at 0.5 and the hold at 0.6 were never sampled: still one toggle
    assert teleop.get().jaws == (1, 0)
    assert not teleop.done
    now[0] = 2.0
    c = teleop.get()
    assert c.jaws == (1, 1) and teleop.done
    np.testing.assert_array_equal(c.v_xyz_mps, 0.0)

    path = tmp_path / "teleop.json"
    path.write_text(json.dumps([{"t": 0, "v": [0, 0, 0.01], "buttons": [0, 0]},
                                [1.0, [0, 0, 0], [0, 0]]]))
    assert ScriptedTeleop.from_file(path).steps[0][1][2] == 0.01
    path.write_text(json.dumps([[0.0, [0, 0], [0, 0]]]))
    with pytest.raises(TeleopError, match=r"teleop.json: step 0"):
        ScriptedTeleop.from_file(path)


# ---- keyboard -----------------------------------------------------------------------------------

def _lflag(fd):
    import termios
    return termios.tcgetattr(fd)[3]


def test_terminal_keys_on_a_pty_cbreak_commands_and_restore():
    import termios

    from diffusion_policy.env.real.keyboard import Command, KeySource, TerminalKeys

    master, slave = os.openpty()
    try:
        before = termios.tcgetattr(slave)
        assert _lflag(slave) & termios.ICANON and _lflag(slave) & termios.ECHO
        keys = TerminalKeys(slave)
        assert isinstance(keys, KeySource)
        with keys:
            assert not _lflag(slave) & termios.ICANON and not _lflag(slave) & termios.ECHO
            assert _lflag(slave) & termios.ISIG  # Ctrl-C still interrupts
            os.write(master, b"c\x1b[As")  # an arrow key between two commands is ignored
            assert _wait(lambda: len(keys._events) >= 2)
            assert [e.command for e in keys.poll()] == [Command.START, Command.STOP_SAVE]
            os.write(master, b"\x7fy\x7fn")
            assert _wait(lambda: len(keys._events) >= 4)
            assert [e.command for e in keys.poll()] == [
                Command.DELETE_REQUEST, Command.DELETE_CONFIRM,
                Command.DELETE_REQUEST, Command.DELETE_CANCEL]
            os.write(master, b"rhRH")
            assert _wait(lambda: len(keys._events) >= 4)
            assert [e.command for e in keys.poll()] == [Command.RECOVER, Command.HOME] * 2
            os.write(master, b"13q")
            assert _wait(lambda: len(keys._events) >= 3)
            events = keys.poll()
            assert [(e.command, e.label) for e in events] == [
                (Command.LABEL, "success"), (Command.LABEL, "one_leg_only"), (Command.QUIT, None)]
            assert keys.poll() == []
        assert termios.tcgetattr(slave) == before
    finally:
        os.close(master)
        os.close(slave)


def test_terminal_restored_after_ctrl_c_in_a_child_process():
    import pty
    import sys

    script = (
        "import termios, time\n"
        "from diffusion_policy.env.real.keyboard import TerminalKeys\n"
        "before = termios.tcgetattr(0)\n"
        "try:\n"
        "    with TerminalKeys(0):\n"
        "        cbreak = not termios.tcgetattr(0)[3] & termios.ICANON\n"
        "        print('READY', cbreak, flush=True)\n"
        "        time.sleep(10)\n"
        "except KeyboardInterrupt:\n"
        "    print('RESTORED', termios.tcgetattr(0) == before, flush=True)\n")
    pid, fd = pty.fork()
    if pid == 0:  # child: the pty is its controlling terminal, so Ctrl-C is a real SIGINT
        os.execv(sys.executable, [sys.executable, "-c", script])
    out = b""

    def read_until(word):
        nonlocal out
        while not re.search(word + rb" \w+\r?\n", out) and time.monotonic() < deadline:
            try:
                out += os.read(fd, 1024)
            except OSError:  # the child has exited
                return

    try:
        deadline = time.monotonic() + 30
        read_until(b"READY")
        assert b"READY True" in out, out
        os.write(fd, b"\x03")
        read_until(b"RESTORED")
        assert b"RESTORED True" in out, out
    finally:
        _, status = os.waitpid(pid, 0)
        os.close(fd)
    assert os.waitstatus_to_exitcode(status) == 0


def test_pipe_and_scripted_keys():
    from diffusion_policy.env.real.keyboard import (KEY_HELP, KEY_MAP, LABEL_KEYS, Command,
                                                    KeyboardError, ScriptedKeys, TerminalKeys,
                                                    open_keyboard)
    from diffusion_policy.env.base import FAILURE_REASONS

    r, w = os.pipe()
    try:
        keys = open_keyboard("auto", fd=r) if not os.environ.get("DISPLAY") else TerminalKeys(r)
        assert isinstance(keys, TerminalKeys) and not keys.is_tty
        with keys:
            os.write(w, b"cs")
            os.close(w)
            w = -1
            assert _wait(lambda: keys.eof)
            assert [e.command for e in keys.poll()] == [Command.START, Command.STOP_SAVE]
    finally:
        os.close(r)
        if w >= 0:
            os.close(w)

    now = [0.0]
    scripted = ScriptedKeys([(0.0, "c"), (2.0, "s"), (2.5, "backspace"), (2.6, "y")],
                            clock=lambda: now[0]).start()
    assert [e.command for e in scripted.poll()] == [Command.START]
    now[0] = 3.0
    assert [e.command for e in scripted.poll()] == [
        Command.STOP_SAVE, Command.DELETE_REQUEST, Command.DELETE_CONFIRM]
    assert scripted.done
    now[0] = 0.0
    spec = ScriptedKeys.from_spec("0.5:c, 3:s 3.5:backspace 3.6:y 4:2", clock=lambda: now[0])
    spec.start()
    now[0] = 10.0
    assert [(e.command, e.label) for e in spec.poll()] == [
        (Command.START, None), (Command.STOP_SAVE, None), (Command.DELETE_REQUEST, None),
        (Command.DELETE_CONFIRM, None), (Command.LABEL, FAILURE_REASONS[0])]
    with pytest.raises(KeyboardError, match="seconds:key"):
        ScriptedKeys.from_spec("3:enter")
    now[0] = 0.0
    spec = ScriptedKeys.from_spec("1:r 2:h 2.5:backspace 2.6:r", clock=lambda: now[0]).start()
    now[0] = 1.5
    assert [e.command for e in spec.poll()] == [Command.RECOVER]
    now[0] = 3.0  # r right after Backspace answers the delete prompt, as any key does
    assert [e.command for e in spec.poll()] == [Command.HOME, Command.DELETE_REQUEST,
                                                Command.DELETE_CANCEL]

    from diffusion_policy.env.base import SIM_ONLY_REASONS
    real_reasons = [r for r in FAILURE_REASONS if r not in SIM_ONLY_REASONS]
    assert set(LABEL_KEYS.values()) == {"success", *real_reasons}  # one key each, none for sim-only reasons
    assert all(reason in KEY_HELP for reason in real_reasons)
    assert "unstable_physics" not in KEY_HELP
    first = KEY_HELP.splitlines()[0]  # the line demo_real.py prints
    assert "| r recover from a protective stop" in first and "| h home (slow)" in first
    for key, command in KEY_MAP.items():
        if key.isalpha():
            assert f" {key} " in first, (key, command)
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        with pytest.raises(KeyboardError, match="terminal"):
            open_keyboard("display")


def test_scripted_key_file_sends_recover_and_home(tmp_path):
    import json

    from omegaconf import OmegaConf

    from diffusion_policy.env.real.keyboard import Command
    from diffusion_policy.env.real.session import open_keys

    path = tmp_path / "keys.json"
    path.write_text(json.dumps([[0.0, "r"], [0.0, "h"], [0.0, "q"]]))
    keys = open_keys(OmegaConf.create({"kind": "script", "script": str(path)})).start()
    assert [e.command for e in keys.poll()] == [Command.RECOVER, Command.HOME, Command.QUIT]
    assert keys.done


def test_terminal_keys_stop_cleanly_on_a_hung_up_terminal():
    import termios

    from diffusion_policy.env.real.keyboard import Command, TerminalKeys

    master, slave = os.openpty()
    try:
        keys = TerminalKeys(slave).start()
        os.write(master, b"c")
        assert _wait(lambda: len(keys._events) == 1)
        os.close(master)  # hang-up: the slave now answers EIO
        master = -1
        with pytest.raises(termios.error):
            termios.tcgetattr(slave)
        assert _wait(lambda: keys.eof)  # the reader saw the hang-up and ended
        keys.stop()  # restoring a dead terminal must not raise
        keys.stop()
        assert [e.command for e in keys.poll()] == [Command.START]
    finally:
        if master >= 0:
            os.close(master)
        os.close(slave)


# ---- session: Ctrl-C, SIGTERM and SIGHUP end the same way ---------------------------------------

SESSION_CHILD = """
import sys, time
from diffusion_policy.env.real.keyboard import TerminalKeys
from diffusion_policy.env.real.session import StatusLine, shutdown_signals_as_keyboard_interrupt

marker, log_path = sys.argv[1], sys.argv[2]
shutdown_signals_as_keyboard_interrupt()
status = StatusLine(0.0, stream=sys.stderr, log_stream=open(log_path, "w"))
how = "no signal"
keys = TerminalKeys(0).start()
try:
    print("READY", flush=True)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        status.show(f"running {time.monotonic():.2f}")
        time.sleep(0.005)
except KeyboardInterrupt as e:
    how = f"KeyboardInterrupt {e}"
    status.say("interrupted: stopping")
finally:
    keys.stop()
    status.say("stopped")
    print("bye", flush=True)  # stdout is the same terminal: must not raise after a hang-up
    sys.stderr.write("stderr still fine\\n")
    with open(marker, "w") as f:
        f.write(how)
"""


@pytest.mark.parametrize("how", ["hangup", "sighup", "sigterm"])
def test_session_ends_through_finally_on_hangup_and_signals(tmp_path, how):
    """A child on a real pty (its controlling terminal, as over SSH) with the shutdown handlers
    and a StatusLine: closing the pty master (the SSH connection dropping: the kernel sends
    SIGHUP and every later write gets EIO), or SIGHUP/SIGTERM alone, must unwind through the
    child's ``finally`` and exit 0."""
    import pty
    import signal
    import sys

    marker, log_path = tmp_path / "marker", tmp_path / "session.log"
    pid, fd = pty.fork()
    if pid == 0:
        os.execv(sys.executable, [sys.executable, "-c", SESSION_CHILD, str(marker), str(log_path)])
    out = b""

    def read_until(word, deadline):
        nonlocal out
        while word not in out and time.monotonic() < deadline:
            try:
                out += os.read(fd, 4096)
            except OSError:
                return

    try:
        read_until(b"READY", time.monotonic() + 30)
        assert b"READY" in out, out
        if how == "hangup":
            os.close(fd)
            fd = -1
        else:
            os.kill(pid, signal.SIGHUP if how == "sighup" else signal.SIGTERM)
            read_until(b"stderr still fine", time.monotonic() + 10)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            time.sleep(0.02)
        else:
            os.kill(pid, signal.SIGKILL)
            _, status = os.waitpid(pid, 0)
            pytest.fail(f"the child did not exit: {out[-300:]!r}")
    finally:
        if fd >= 0:
            os.close(fd)
    assert os.waitstatus_to_exitcode(status) == 0, out[-500:]
    sig = "SIGTERM" if how == "sigterm" else "SIGHUP"
    assert marker.read_text() == f"KeyboardInterrupt {sig}"
    log = log_path.read_text()  # the log stream kept every message, terminal or not
    assert "interrupted: stopping" in log and "stopped" in log
    if how != "hangup":  # the terminal was alive: everything reached it
        assert b"interrupted: stopping" in out and b"stopped" in out and b"bye" in out


def test_old_signal_function_name_still_works():
    from diffusion_policy.env.real import session

    assert session.sigterm_as_keyboard_interrupt is session.shutdown_signals_as_keyboard_interrupt


def test_status_line_stops_writing_to_a_hung_up_terminal():
    import io

    from diffusion_policy.env.real.session import StatusLine

    master, slave = os.openpty()
    stream = os.fdopen(os.dup(slave), "w")
    try:
        log = io.StringIO()
        status = StatusLine(0.0, stream=stream, log_stream=log)
        assert status.tty
        status.say("before")
        assert _wait(lambda: b"before" in os.read(master, 100))
        os.close(master)  # the SSH connection drops
        master = -1
        status.show("a status line")  # EIO: must not raise
        status.say("after")
        assert status.terminal_gone
        assert log.getvalue().endswith(" after\n")
        stream.write("x" * 10000)  # the dead descriptor now takes anything
        stream.flush()
        assert os.path.samestat(os.fstat(stream.fileno()), os.stat(os.devnull))
    finally:
        stream.close()
        if master >= 0:
            os.close(master)
        os.close(slave)


def test_status_line_survives_a_dead_pipe_and_keeps_logging():
    import io

    from diffusion_policy.env.real.session import StatusLine

    r, w = os.pipe()
    stream = os.fdopen(w, "w")
    log = io.StringIO()
    status = StatusLine(0.0, stream=stream, log_stream=log)
    status.say("first")
    assert os.read(r, 100) == b"first\n"
    os.close(r)  # the reader is gone: the next write gets EPIPE
    status.say("second")
    status.show("a status", force=True)
    status.say("third")
    assert status.terminal_gone
    assert [line.split(" ", 2)[2] for line in log.getvalue().splitlines()] == [
        "first", "second", "third"]
    stream.write("later writes to the same descriptor go nowhere\n")
    stream.flush()
    stream.close()
