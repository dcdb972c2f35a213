"""Jaw-board safety on the host side: the driver never opens the port at a baud rate that resets an
Uno R4 (1200 on both boards, 2400 on the WiFi board), whatever path opens it."""
from __future__ import annotations


import pytest
import serial

from diffusion_policy.env.real.fake_arduino import FakeArduino
from diffusion_policy.env.real.jaws import BAUDRATE, RESET_BAUDRATES, SerialJaws, find_port

from test_real_devices import _wait

pytestmark = pytest.mark.realtime  # wall-clock deadlines: `make test` runs these alone (pytest.ini)

FAST = dict(ack_timeout_s=0.05, retries=2, heartbeat_s=0.05, link_timeout_s=0.3, reconnect_s=0.05)


@pytest.fixture
def opened(monkeypatch) -> list[int]:
    """The baud rate of every port the driver opens (the real pyserial still opens it)."""
    rates: list[int] = []
    real_serial = serial.Serial

    def recording_serial(port, baudrate, *args, **kwargs):
        rates.append(baudrate)
        return real_serial(port, baudrate, *args, **kwargs)

    monkeypatch.setattr(serial, "Serial", recording_serial)
    return rates


@pytest.mark.parametrize("baud,board", [(1200, "Uno R4 (Minima or WiFi)"), (2400, "Uno R4 WiFi")])
def test_reset_baud_rates_are_refused_naming_board_and_fix(baud, board):
    assert baud in RESET_BAUDRATES
    with pytest.raises(ValueError) as err:
        SerialJaws("/dev/null", baudrate=baud)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(f"baudrate={baud} ") and board in msg and msg.endswith("use 115200")


def test_reset_baud_rate_assigned_later_is_refused(opened):
    driver = SerialJaws("/dev/null")
    for baud in (1200, 2400):
        with pytest.raises(ValueError, match=f"baudrate={baud}"):
            driver.baudrate = baud
    assert driver.baudrate == BAUDRATE
    driver._baudrate = 2400  # even past the setter, opening refuses before touching the port
    with pytest.raises(ValueError, match="baudrate=2400"):
        driver._open()
    assert opened == []


def test_connect_and_reconnect_open_only_at_115200(tmp_path, opened):
    link = tmp_path / "ttyJAWS"
    with FakeArduino(watchdog_ms=200, link_path=link) as fake, \
            SerialJaws(str(link), **FAST) as driver:
        assert driver.set(1, 0)
        fake.pull_cable(close=True)  # the port vanishes: the driver reconnects through _open()
        assert _wait(lambda: not driver.state().link_ok, 1.0)
        fake.plug_cable()
        assert _wait(lambda: driver.state().link_ok, 2.0)
    assert len(opened) >= 2 and set(opened) == {BAUDRATE}


def test_find_port_lists_ports_without_opening_any(monkeypatch):
    class Info:
        def __init__(self, device, vid, pid):
            self.device, self.vid, self.pid, self.serial_number = device, vid, pid, "X1"

    def no_open(*args, **kwargs):
        raise AssertionError("find_port opened a port")

    from serial.tools import list_ports
    monkeypatch.setattr(list_ports, "comports",
                        lambda: [Info("/dev/ttyUSB0", 0x0403, 0x6001),
                                 Info("/dev/ttyACM3", 0x2341, 0x1002)])
    monkeypatch.setattr(serial, "Serial", no_open)
    assert find_port() == "/dev/ttyACM3"
