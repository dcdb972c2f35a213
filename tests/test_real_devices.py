"""Real-cell devices against faithful fakes: the jaw driver talking to the fake board over a real
pty (handshake, acks, retries, watchdog, cable pulls, reconnects), the SpaceMouse mapping under the
real pyspacemouse device class over a fake HID object, and the keyboard reader on a real pty."""
from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from diffusion_policy.env.real.fake_arduino import FakeArduino
from diffusion_policy.env.real.jaws import (JawDevice, JawError, JawFault, SerialJaws, find_port)

FAST = dict(ack_timeout_s=0.05, retries=2, heartbeat_s=0.05, link_timeout_s=0.2, reconnect_s=0.05)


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
    assert not any(line.startswith("J") for line in fake.received[n_sent:])
    with pytest.raises(ValueError, match="use 0"):
        jaws.set(2, 0)


def test_heartbeat_keeps_the_watchdog_fed(fake, jaws):
    assert jaws.set(0, 1)
    time.sleep(0.6)  # three watchdog periods without a jaw command
    assert fake.mode == "RUN" and fake.trips == 0
    assert sum(line.startswith("H ") for line in fake.received) >= 5
    assert jaws.state().faults == JawFault.NONE


def test_lost_ack_is_retried_with_the_same_seq(fake, jaws):
    fake.drop_replies(1)
    assert jaws.set(1, 1) is True
    sent = [line for line in fake.received if line.startswith("J ")]
    assert len(sent) == 2 and sent[0] == sent[1]  # the retry repeats the seq: idempotent
    assert jaws.state().faults == JawFault.NONE


def test_ack_timeout_is_bounded_and_flagged(fake, jaws):
    fake.drop_replies(3)  # the first try and both retries go unanswered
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


def test_state_never_waits_on_the_port(fake, jaws):
    fake.drop_replies(100)
    worst = 0.0
    done = threading.Event()
    threading.Thread(target=lambda: (jaws.set(1, 0), done.set()), daemon=True).start()
    while not done.is_set():
        t0 = time.perf_counter()
        jaws.state()
        worst = max(worst, time.perf_counter() - t0)
    assert worst < jaws.ack_timeout_s, worst  # far below any port wait (GIL switches aside)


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
