"""Host driver for the jaw-valve board (firmware/jaw_valves, protocol v1) over USB serial.

``SerialJaws`` owns the port from one background thread: it finds the board by USB VID:PID,
checks the banner's protocol version, sends jaw commands with acknowledgements, timeouts and
retries, keeps the board's watchdog fed with heartbeats, reconnects after a cable pull and reads the
applied valve state back as the ``jaw_state`` observation. Callers never touch the port, so no call
blocks a control loop longer than its stated bound. It never opens a port at 1200 or 2400 baud
(``RESET_BAUDRATES``: rates at which an Uno R4 resets into a bootloader instead of talking).
"""
from __future__ import annotations

import enum
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

PROTOCOL_VERSION = 1
BAUDRATE = 115200
_READ_WAIT_S = 0.002  # the I/O thread's poll period; set once (changing it re-configures the tty)
# Arduino Uno R4 Minima, Uno R4 WiFi (ESP32-S3 USB bridge), Uno R4 WiFi (RA4M1 native USB).
UNO_R4_USB_IDS: tuple[tuple[int, int], ...] = ((0x2341, 0x0069), (0x2341, 0x1002),
                                                (0x2341, 0x006D))
SETUP_HINT = "see firmware/jaw_valves/README.md (udev rule, dialout group, flashing)"
# Opening the port at these rates resets the board instead of talking to it: at 1200 the Minima's
# USB serial (the core's 1200-baud touch) and the WiFi board's USB bridge restart the RA4M1 in its
# bootloader; at 2400 the WiFi board's bridge restarts it in the chip's ROM boot mode, where it
# stays until the board is power-cycled. On the WiFi board any other rate becomes the rate of the
# bridge's UART to the sketch, so it must be the sketch's SERIAL_BAUD (115200).
RESET_BAUDRATES: dict[int, str] = {
    1200: "resets an Uno R4 (Minima or WiFi) into its bootloader",
    2400: "resets an Uno R4 WiFi into its ROM bootloader (its USB bridge's reset rate)",
}

log = logging.getLogger(__name__)


class JawError(RuntimeError):
    """The board cannot be found, opened, or speaks an unexpected protocol."""


class JawFault(enum.IntFlag):
    """Faults latched since the last ``clear_faults()``; an episode with any of them is flagged."""

    NONE = 0
    LINK_LOST = 1  # no reply within link_timeout_s, or the port vanished
    WATCHDOG = 2  # the board's watchdog tripped (its valves went to the safe state)
    REBOOTED = 4  # the board restarted (valves de-energised at reset)
    ACK_TIMEOUT = 8  # a jaw command was not acknowledged after all retries
    PROTOCOL_ERROR = 16  # the board answered ERR or an unparsable line


@dataclass(frozen=True)
class JawState:
    """The jaws as the board last reported them.

    ``jaws`` is the applied ``(g_L, g_R)`` (1 = closed), ``t_s`` the host-clock time of that report,
    ``commanded`` the last request given to ``set()``, ``mode`` the board mode (BOOT, RUN, SAFE, or
    UNKNOWN before the first report), ``trips`` the board's watchdog-trip count since its boot.
    """

    jaws: tuple[int, int]
    t_s: float
    commanded: tuple[int, int] | None
    mode: str
    trips: int
    link_ok: bool
    faults: JawFault

    def as_obs(self) -> np.ndarray:
        """The ``jaw_state`` observation, shape (2,) float32."""
        return np.asarray(self.jaws, dtype=np.float32)


@runtime_checkable
class JawDevice(Protocol):
    """What a cell needs from the jaws; ``SerialJaws`` (board or fake board on a pty) implements it.

    - ``start()``: connect (raises ``JawError`` with the fix in one line); ``stop()``: release.
    - ``set(left, right, wait=True) -> bool``: command the jaws; with ``wait`` blocks at most
      ``command_timeout_s`` and returns whether the board acknowledged; without, returns at once.
    - ``state() -> JawState``: never blocks on I/O.
    - ``clear_faults()``: reset the latched faults (call at the start of an episode).
    """

    def start(self) -> "JawDevice": ...

    def stop(self) -> None: ...

    def set(self, left: int, right: int, wait: bool = True) -> bool: ...

    def state(self) -> JawState: ...

    def clear_faults(self) -> None: ...


def find_port(usb_ids: Sequence[tuple[int, int]] = UNO_R4_USB_IDS,
              serial_number: str | None = None) -> str:
    """The device path of the first serial port whose USB VID:PID (and serial) matches."""
    from serial.tools import list_ports

    for info in sorted(list_ports.comports(), key=lambda p: p.device):
        if (info.vid, info.pid) not in set(usb_ids):
            continue
        if serial_number is not None and info.serial_number != serial_number:
            continue
        return info.device
    ids = "/".join(f"{v:04x}:{p:04x}" for v, p in usb_ids)
    which = f" with serial {serial_number}" if serial_number else ""
    raise JawError(f"no jaw board (USB {ids}{which}) found: plug it in or pass port=/dev/ttyACM0; "
                   f"{SETUP_HINT}")


def check_baudrate(baudrate: int) -> int:
    """``baudrate`` as an int; ``ValueError`` for a rate in ``RESET_BAUDRATES``."""
    why = RESET_BAUDRATES.get(int(baudrate))
    if why is not None:
        raise ValueError(f"baudrate={baudrate} {why}: use {BAUDRATE}")
    return int(baudrate)


def _parse_banner(line: str) -> dict[str, str]:
    fields = dict(tok.split("=", 1) for tok in line.split()[1:] if "=" in tok)
    if line.split()[:1] != ["JAWS"] or "proto" not in fields:
        raise JawError(f"unexpected banner {line!r}: is firmware/jaw_valves flashed on this board?")
    return fields


def _bit(value) -> int:
    if value in (0, 1) or value is True or value is False:
        return int(value)
    raise ValueError(f"jaw command {value!r}: use 0 (open) or 1 (closed)")


class SerialJaws:
    """The jaw board over pyserial. Use as a context manager or ``start()``/``stop()``.

    Args:
        port: device path; ``None`` finds the board by ``usb_ids`` (and ``serial_number``) at
            every (re)connect, so a board that comes back as another ttyACM is found again.
        ack_timeout_s: wait for an ``OK`` before resending the same command (same seq).
        retries: resends before ``ACK_TIMEOUT``; ``set(wait=True)`` returns within
            ``command_timeout_s = (retries + 1) * ack_timeout_s`` plus a few ms.
        heartbeat_s: heartbeat period when no command is sent (keep well under the board's
            watchdog, default 500 ms).
        link_timeout_s: no reply for this long marks the link lost and starts reconnecting.
        reconnect_s: period of reconnection attempts.
        clock: the host clock stamped on ``JawState.t_s`` (the cell's clock).
    """

    def __init__(self, port: str | None = None, *, serial_number: str | None = None,
                 usb_ids: Sequence[tuple[int, int]] = UNO_R4_USB_IDS, baudrate: int = BAUDRATE,
                 ack_timeout_s: float = 0.05, retries: int = 2, heartbeat_s: float = 0.1,
                 link_timeout_s: float = 0.5, reconnect_s: float = 0.25,
                 handshake_timeout_s: float = 1.0, clock: Callable[[], float] = time.monotonic):
        self.baudrate = baudrate  # refuses the reset rates, here and on any later assignment
        if heartbeat_s >= link_timeout_s:
            raise ValueError(f"heartbeat_s={heartbeat_s} must be below link_timeout_s="
                             f"{link_timeout_s}")
        self.port, self.serial_number, self.usb_ids = port, serial_number, tuple(usb_ids)
        self.ack_timeout_s, self.retries = ack_timeout_s, int(retries)
        self.heartbeat_s, self.link_timeout_s = heartbeat_s, link_timeout_s
        self.reconnect_s, self.handshake_timeout_s = reconnect_s, handshake_timeout_s
        self.clock = clock
        self.command_timeout_s = (self.retries + 1) * ack_timeout_s
        self.banner: dict[str, str] = {}

        self._cv = threading.Condition()
        self._serial = None
        self._rx = bytearray()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._seq = 0
        # Shared state, guarded by _cv.
        self._jaws, self._t_s = (0, 0), float("nan")
        self._mode, self._trips, self._uptime_ms = "UNKNOWN", 0, 0
        self._commanded: tuple[int, int] | None = None
        self._link_ok = False
        self._faults = JawFault.NONE
        self._request: tuple[int, int, int] | None = None  # (request id, left, right) not yet sent
        self._request_id = 0
        self._done: dict[int, bool] = {}  # request id -> acknowledged?
        self._pending: dict | None = None  # the J in flight: seq, jaws, request id, sent_s, tries
        self._last_tx_s = self._last_rx_s = 0.0
        self._next_connect_s = 0.0

    @property
    def baudrate(self) -> int:
        return self._baudrate

    @baudrate.setter
    def baudrate(self, value: int) -> None:
        self._baudrate = check_baudrate(value)

    # ---- public API ----------------------------------------------------------------------------
    def start(self) -> "SerialJaws":
        """Connect and handshake in the caller's thread (raises ``JawError``), then serve."""
        if self._thread is not None:
            return self
        self._connect()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="jaws-serial", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close()
        with self._cv:
            self._link_ok = False
            self._cv.notify_all()

    def __enter__(self) -> "SerialJaws":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def set(self, left: int, right: int, wait: bool = True) -> bool:
        """Command the jaws (1 = closed). False when the link is down or no ack came in time.

        Repeating the applied command while the board is in RUN sends nothing (heartbeats keep
        the watchdog fed), so calling this every control step is cheap.
        """
        jaws = (_bit(left), _bit(right))
        deadline = time.monotonic() + self.command_timeout_s + 0.02
        with self._cv:
            if not self._link_ok:
                return False
            self._commanded = jaws
            pending = self._pending["jaws"] if self._pending else None
            if self._request is None and pending is None and self._jaws == jaws \
                    and self._mode == "RUN":
                return True
            if pending == jaws and self._request is None:
                rid = self._pending["rid"]
            else:
                self._request_id += 1
                rid = self._request_id
                self._request = (rid, *jaws)
                self._wake_io()
            self._cv.notify_all()
            if not wait:
                return True
            while rid not in self._done:
                left_s = deadline - time.monotonic()
                if left_s <= 0 or not self._link_ok:
                    return False
                self._cv.wait(left_s)
            return self._done[rid]

    def _finish(self, rid: int, acknowledged: bool) -> None:
        """Record a request's outcome (caller holds the lock); keeps only the recent ones."""
        self._done[rid] = acknowledged
        if len(self._done) > 256:  # set(wait=False) results nobody reads
            self._done = {k: v for k, v in self._done.items() if k > rid - 64}

    def _wake_io(self) -> None:
        """Cut the I/O thread's read wait short so a new command goes out at once."""
        ser = self._serial
        if ser is not None and hasattr(ser, "cancel_read"):
            try:
                ser.cancel_read()
            except (OSError, ValueError):
                pass  # closing under us: the thread notices on its next read

    def state(self) -> JawState:
        with self._cv:
            return JawState(self._jaws, self._t_s, self._commanded, self._mode, self._trips,
                            self._link_ok, self._faults)

    def clear_faults(self) -> None:
        with self._cv:
            self._faults = JawFault.NONE

    def wait_for(self, predicate: Callable[[JawState], bool], timeout_s: float) -> bool:
        """Block until ``predicate(state())`` holds or the timeout passes (for scripts, tests)."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                st = JawState(self._jaws, self._t_s, self._commanded, self._mode, self._trips,
                              self._link_ok, self._faults)
                if predicate(st):
                    return True
                left_s = deadline - time.monotonic()
                if left_s <= 0:
                    return False
                self._cv.wait(min(left_s, 0.05))

    # ---- connection ----------------------------------------------------------------------------
    def _open(self):
        import serial

        baudrate = check_baudrate(self._baudrate)  # every (re)connect opens through here
        port = self.port if self.port is not None else find_port(self.usb_ids, self.serial_number)
        try:
            # exclusive: a second process (a serial monitor, a stale demo) must not share the board.
            # pyserial raises DTR on open: the R4's USB serial only passes bytes to the sketch then.
            ser = serial.Serial(port, baudrate, timeout=_READ_WAIT_S, write_timeout=0.05,
                                exclusive=True)
        except serial.SerialException as e:
            hint = "; add your user to the dialout group" if "ermission" in str(e) else ""
            raise JawError(f"cannot open jaw board port {port}: {e}{hint}; {SETUP_HINT}") from e
        return ser

    def _connect(self) -> None:
        """Open, check the banner, read the state. Raises JawError; on success the link is up."""
        ser = self._open()
        try:
            ser.reset_input_buffer()
            self._serial, self._rx = ser, bytearray()
            self._send("V")
            deadline = time.monotonic() + self.handshake_timeout_s
            banner = state = None
            sent_s = False
            while time.monotonic() < deadline and state is None:
                line = self._readline(deadline)
                if line is None:
                    break
                if line.startswith("JAWS"):
                    banner = _parse_banner(line)
                    if banner["proto"] != str(PROTOCOL_VERSION):
                        raise JawError(f"jaw board speaks protocol {banner['proto']}, this driver "
                                       f"{PROTOCOL_VERSION}: re-flash firmware/jaw_valves")
                    if not sent_s:
                        self._send("S")
                        sent_s = True
                elif line.startswith("ST ") and banner is not None:
                    state = line
            if banner is None or state is None:
                raise JawError(f"jaw board on {ser.port} did not answer the handshake within "
                               f"{self.handshake_timeout_s} s: is firmware/jaw_valves flashed?")
        except BaseException:
            self._serial = None
            ser.close()
            raise
        now = time.monotonic()
        with self._cv:
            self.banner = banner
            self._link_ok = True
            self._last_rx_s = self._last_tx_s = now
            self._pending = self._request = None
            self._handle_line(state, now)
            self._cv.notify_all()
        log.info("jaw board on %s: fw %s, safe state %s, watchdog %s ms", ser.port,
                 banner.get("fw"), banner.get("safe"), banner.get("wd_ms"))

    def _readline(self, deadline: float) -> str | None:
        while time.monotonic() < deadline:
            line = self._pop_line()
            if line is not None:
                return line
            self._read_some()
        return self._pop_line()

    def _read_some(self) -> None:
        """Read what has arrived, waiting at most _READ_WAIT_S for the first byte."""
        ser = self._serial
        n = ser.in_waiting
        data = ser.read(n if n > 0 else 1)
        if data:
            self._rx += data
            if ser.in_waiting:
                self._rx += ser.read(ser.in_waiting)

    def _pop_line(self) -> str | None:
        i = self._rx.find(b"\n")
        if i < 0:
            if len(self._rx) > 256:  # garbage without newlines: keep the buffer bounded
                del self._rx[:-64]
            return None
        raw = bytes(self._rx[:i]).rstrip(b"\r")
        del self._rx[:i + 1]
        return raw.decode("ascii", "replace")

    def _send(self, line: str) -> None:
        self._serial.write(line.encode("ascii") + b"\n")
        self._last_tx_s = time.monotonic()

    def _close(self) -> None:
        ser, self._serial = self._serial, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001 - a vanished device may fail to close
                pass

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) % 65536
        return self._seq

    # ---- the I/O thread ------------------------------------------------------------------------
    def _run(self) -> None:
        import serial

        while not self._stop.is_set():
            if self._serial is None:
                self._reconnect()
                continue
            try:
                self._read_some()
                now = time.monotonic()
                while (line := self._pop_line()) is not None:
                    with self._cv:
                        self._handle_line(line, now)
                        self._cv.notify_all()
                self._service(now)
            except (serial.SerialException, OSError, TypeError, AttributeError) as e:
                # TypeError/AttributeError: pyserial on a port closed underneath it.
                self._link_lost(f"serial error: {e}")

    def _reconnect(self) -> None:
        now = time.monotonic()
        if now < self._next_connect_s:
            self._stop.wait(min(0.01, self._next_connect_s - now))
            return
        self._next_connect_s = now + self.reconnect_s
        try:
            self._connect()
            log.warning("jaw board link restored on %s", self._serial.port)
        except JawError as e:
            log.debug("jaw board reconnect failed: %s", e)

    def _link_lost(self, why: str) -> None:
        if self._serial is not None:
            log.error("jaw board link lost (%s); holding last state, reconnecting", why)
        self._close()
        with self._cv:
            self._link_ok = False
            self._faults |= JawFault.LINK_LOST
            if self._pending is not None:
                self._finish(self._pending["rid"], False)
            if self._request is not None:
                self._finish(self._request[0], False)
            self._pending = self._request = None
            self._cv.notify_all()
        self._next_connect_s = time.monotonic() + self.reconnect_s

    def _service(self, now: float) -> None:
        """Send what is due: a new command, a retry, a heartbeat; detect a silent link.

        Decides under the lock, writes outside it, so state() and set() never wait on the port.
        """
        msg = None
        with self._cv:
            if now - self._last_rx_s > self.link_timeout_s:
                silent = True
            else:
                silent = False
                if self._request is not None:
                    rid, left, right = self._request
                    self._request = None
                    if self._pending is not None:  # superseded before its ack: not done
                        self._finish(self._pending["rid"], False)
                    self._pending = dict(seq=self._next_seq(), jaws=(left, right), rid=rid,
                                         sent_s=now, tries=1)
                    msg = f"J {left} {right} {self._pending['seq']}"
                elif self._pending is not None and \
                        now - self._pending["sent_s"] > self.ack_timeout_s:
                    p = self._pending
                    if p["tries"] > self.retries:
                        log.error("jaw command J %d %d not acknowledged after %d tries",
                                  *p["jaws"], p["tries"])
                        self._faults |= JawFault.ACK_TIMEOUT
                        self._finish(p["rid"], False)
                        self._pending = None
                        self._cv.notify_all()
                    else:
                        p["tries"] += 1
                        p["sent_s"] = now
                        msg = f"J {p['jaws'][0]} {p['jaws'][1]} {p['seq']}"
                elif now - self._last_tx_s >= self.heartbeat_s:
                    msg = f"H {self._next_seq()}"
        if silent:
            self._link_lost(f"no reply for {self.link_timeout_s} s")
        elif msg is not None:
            self._send(msg)

    def _handle_line(self, line: str, now: float) -> None:
        """Update the shared state from one board line (caller holds the lock)."""
        tok = line.split()
        try:
            kind = tok[0] if tok else ""
            if kind == "OK" and len(tok) == 4:
                jaws, seq = (int(tok[1]), int(tok[2])), int(tok[3])
                self._report(jaws, now, mode="RUN")
                p = self._pending
                if p is not None and seq == p["seq"]:
                    self._finish(p["rid"], jaws == p["jaws"])
                    self._pending = None
            elif kind == "HB" and len(tok) == 6:
                self._report((int(tok[2]), int(tok[3])), now, mode=tok[4], trips=int(tok[5]))
            elif kind == "ST" and len(tok) == 6:
                uptime = int(tok[5])
                if uptime < self._uptime_ms:
                    self._faults |= JawFault.REBOOTED
                self._uptime_ms = uptime
                self._report((int(tok[1]), int(tok[2])), now, mode=tok[3], trips=int(tok[4]))
            elif kind == "WD" and len(tok) == 4:
                log.error("jaw board watchdog tripped: valves %s %s (safe state)", tok[1], tok[2])
                self._faults |= JawFault.WATCHDOG
                self._report((int(tok[1]), int(tok[2])), now, mode="SAFE", trips=int(tok[3]))
            elif kind == "JAWS":
                _parse_banner(line)
                if self._mode != "UNKNOWN":  # unsolicited: the board has restarted
                    self._faults |= JawFault.REBOOTED
                    self._report((0, 0), now, mode="BOOT", trips=0)
                self._last_rx_s = now
            else:
                raise ValueError(line)
        except (ValueError, JawError):
            log.error("jaw board sent %r", line)
            self._faults |= JawFault.PROTOCOL_ERROR

    def _report(self, jaws: tuple[int, int], now: float, mode: str,
                trips: int | None = None) -> None:
        if mode not in ("BOOT", "RUN", "SAFE") or any(j not in (0, 1) for j in jaws):
            raise ValueError(mode)
        if mode == "SAFE":
            self._faults |= JawFault.WATCHDOG
        if mode == "BOOT" and self._mode in ("RUN", "SAFE"):
            self._faults |= JawFault.REBOOTED
        if trips is not None:
            if trips > self._trips and self._mode != "UNKNOWN":
                self._faults |= JawFault.WATCHDOG
            elif trips < self._trips:
                self._faults |= JawFault.REBOOTED
            self._trips = trips
        self._jaws, self._t_s, self._mode = jaws, self.clock(), mode
        self._last_rx_s = now
