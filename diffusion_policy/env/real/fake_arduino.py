"""A fake jaw-valve board on a pseudo-terminal, speaking the firmware's line protocol.

``JawProtocol`` is a line-by-line port of ``firmware/jaw_valves/jaw_protocol.h`` (a test replays
the same byte scripts through both and demands identical output); ``FakeArduino`` serves it on an
``os.openpty()`` pair so the real serial driver (``jaws.SerialJaws``) talks to it exactly as to the
board, watchdog included. Hooks simulate a cable pull, lost acknowledgements and a board reset, and
let a simulated cell read the valve outputs. It never blocks its caller: it runs in its own thread,
or, as ``FakeArduinoProcess``, in its own process (shared-memory valve readout, same hooks).
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import re
import select
import signal
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from pathlib import Path

FIRMWARE_VERSION = "1.0.0"
PROTOCOL_VERSION = 1
SAFE_STATES = ("HOLD", "OPEN", "CLOSE")
MAX_LINE = 32  # bytes of one command line, without its b"\n"
MAX_TOKENS = 5
_SEPARATORS = re.compile(rb"[ \t]+")


class JawProtocol:
    """The board's state machine: bytes and millisecond times in, reply lines out.

    Mirrors ``jaw::Protocol`` exactly, including C details that shape replies: a NUL byte ends the
    line as a C string would, times wrap at 2**32 ms, and a seq is echoed without leading zeros.
    """

    def __init__(self, safe_state: str = "HOLD", watchdog_ms: int = 500):
        if safe_state not in SAFE_STATES:
            raise ValueError(f"safe_state={safe_state!r}: use one of {SAFE_STATES}")
        self.safe_state = safe_state
        self.watchdog_ms = int(watchdog_ms) & 0xFFFFFFFF
        self._line = bytearray()
        self._overflow = False
        self.left = 0  # valve outputs to apply now (1 = energised = jaw closed)
        self.right = 0
        self.mode = "BOOT"
        self.trips = 0
        self._last_valid_ms = 0

    def banner(self) -> str:
        return (f"JAWS fw={FIRMWARE_VERSION} proto={PROTOCOL_VERSION} safe={self.safe_state} "
                f"wd_ms={self.watchdog_ms}\n")

    def on_byte(self, byte: int, now_ms: int) -> str:
        """Feed one received byte; returns the reply (with its newline) or ``""``."""
        if byte == 0x0D:
            return ""
        if byte != 0x0A:
            if len(self._line) < MAX_LINE:
                self._line.append(byte)
            else:
                self._overflow = True
            return ""
        line, overflow = bytes(self._line), self._overflow
        self._line.clear()
        self._overflow = False
        if overflow:
            return "ERR LONG\n"
        if not line:
            return ""
        return self._handle_line(line.split(b"\0", 1)[0], now_ms & 0xFFFFFFFF)

    def feed(self, data: bytes, now_ms: int) -> list[str]:
        replies = (self.on_byte(b, now_ms) for b in data)
        return [r for r in replies if r]

    def tick(self, now_ms: int) -> str:
        """Trips the watchdog when due; returns the ``WD`` notice or ``""``."""
        if self.mode != "RUN":
            return ""
        if ((now_ms - self._last_valid_ms) & 0xFFFFFFFF) <= self.watchdog_ms:
            return ""
        self.mode = "SAFE"
        self.trips = (self.trips + 1) & 0xFFFFFFFF
        if self.safe_state == "OPEN":
            self.left = self.right = 0
        elif self.safe_state == "CLOSE":
            self.left = self.right = 1
        return f"WD {self.left} {self.right} {self.trips}\n"

    @staticmethod
    def _parse_seq(token: bytes) -> int | None:
        if not 1 <= len(token) <= 5 or not token.isdigit():
            return None
        value = int(token)
        return value if value <= 65535 else None

    def _handle_line(self, line: bytes, now_ms: int) -> str:
        tokens = [t for t in _SEPARATORS.split(line) if t]
        if not tokens:
            return ""
        n = min(len(tokens), MAX_TOKENS + 1)
        cmd = tokens[0]
        if cmd not in (b"V", b"J", b"H", b"S"):
            return "ERR CMD\n"
        if cmd == b"V":
            if n != 1:
                return "ERR ARG\n"
            self._last_valid_ms = now_ms
            return self.banner()
        if cmd == b"S":
            if n != 1:
                return "ERR ARG\n"
            self._last_valid_ms = now_ms
            return f"ST {self.left} {self.right} {self.mode} {self.trips} {now_ms}\n"
        if cmd == b"H":
            seq = self._parse_seq(tokens[1]) if n == 2 else None
            if seq is None:
                return "ERR ARG\n"
            self._last_valid_ms = now_ms
            return f"HB {seq} {self.left} {self.right} {self.mode} {self.trips}\n"
        bits = (b"0", b"1")
        seq = self._parse_seq(tokens[3]) if n == 4 else None
        if seq is None or tokens[1] not in bits or tokens[2] not in bits:
            return "ERR ARG\n"
        self.left, self.right = int(tokens[1]), int(tokens[2])
        self.mode = "RUN"
        self._last_valid_ms = now_ms
        return f"OK {self.left} {self.right} {seq}\n"


class FakeArduino:
    """The jaw board on a pty, served from a background thread.

    ``port`` is the path to open with the driver. With ``link_path`` the fake keeps a symlink there
    pointing at the current pty, like udev's ``/dev/serial/by-id`` link, so the same path works
    again after ``plug_cable()`` re-creates a closed pty.

    Hooks: ``pull_cable(close=False)`` (the board keeps running, bytes are lost both ways; with
    ``close=True`` the pty is closed so the host's reads fail, as when a USB device vanishes),
    ``plug_cable()``, ``drop_replies(n, prefix)`` (lose the next n replies starting with prefix),
    ``reply_delay_s`` (late replies), ``reboot()`` (a reset: valves de-energised, BOOT mode,
    banner), ``valves()`` and ``on_valves`` (called from the fake's thread with ``(left, right)``
    whenever an output changes). ``received`` keeps the last 10,000 lines the board received.
    """

    def __init__(self, safe_state: str = "HOLD", watchdog_ms: int = 500,
                 link_path: str | os.PathLike | None = None,
                 on_valves: Callable[[int, int], None] | None = None, poll_s: float = 0.005):
        self.protocol = JawProtocol(safe_state, watchdog_ms)
        self._safe_state, self._watchdog_ms = safe_state, watchdog_ms
        self.link_path = Path(link_path) if link_path is not None else None
        self.on_valves = on_valves
        self.reply_delay_s = 0.0
        self._poll_s = poll_s
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._connected = True
        self._drop = 0
        self._drop_prefix = ""
        self._delayed: list[tuple[float, bytes]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master = self._slave = -1
        self._slave_name = ""
        self.received: deque[str] = deque(maxlen=10_000)  # lines the board received, for tests
        self._rx_line = bytearray()
        self._open_pty()

    # ---- lifecycle -----------------------------------------------------------------------------
    def start(self) -> "FakeArduino":
        if self._thread is None:
            self._write(self.protocol.banner().encode())
            self._thread = threading.Thread(target=self._run, name="fake-arduino", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._lock:
            self._close_pty()
        if self.link_path is not None and self.link_path.is_symlink():
            self.link_path.unlink()

    def __enter__(self) -> "FakeArduino":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def port(self) -> str:
        return str(self.link_path) if self.link_path is not None else self._slave_name

    # ---- hooks ---------------------------------------------------------------------------------
    def valves(self) -> tuple[int, int]:
        with self._lock:
            return self.protocol.left, self.protocol.right

    @property
    def mode(self) -> str:
        return self.protocol.mode

    @property
    def trips(self) -> int:
        return self.protocol.trips

    def pull_cable(self, close: bool = False) -> None:
        with self._lock:
            self._connected = False
            self._delayed.clear()
            if close:
                self._close_pty()

    def plug_cable(self) -> None:
        with self._lock:
            if self._master < 0:
                self._open_pty()
            self._connected = True

    def drop_replies(self, n: int, prefix: str = "") -> None:
        """Lose the next ``n`` replies that start with ``prefix`` (e.g. ``"OK"``: lost acks)."""
        with self._lock:
            self._drop, self._drop_prefix = int(n), prefix

    def reboot(self) -> None:
        with self._lock:
            self.protocol = JawProtocol(self._safe_state, self._watchdog_ms)
            self._t0 = time.monotonic()
            self._rx_line.clear()
        self._notify_valves((0, 0))
        self._write(self.protocol.banner().encode())

    # ---- internals -----------------------------------------------------------------------------
    def _now_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000.0) & 0xFFFFFFFF

    def _open_pty(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing, no CR/LF translation
        os.set_blocking(self._master, False)
        self._slave_name = os.ttyname(self._slave)
        if self.link_path is not None:
            tmp = self.link_path.with_name(self.link_path.name + ".tmp")
            if tmp.is_symlink() or tmp.exists():
                tmp.unlink()
            tmp.symlink_to(self._slave_name)
            os.replace(tmp, self.link_path)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = -1

    def _write(self, data: bytes) -> None:
        with self._lock:
            if not self._connected or self._master < 0:
                return
            if self.reply_delay_s > 0:
                self._delayed.append((time.monotonic() + self.reply_delay_s, data))
                return
            self._write_locked(data)

    def _write_locked(self, data: bytes) -> None:
        try:
            os.write(self._master, data)
        except (BlockingIOError, OSError):
            pass  # a full buffer on a host that stopped reading: the board drops the reply too

    def _notify_valves(self, valves: tuple[int, int]) -> None:
        if self.on_valves is not None:
            self.on_valves(*valves)

    def _reply(self, text: str) -> None:
        with self._lock:
            if self._drop > 0 and text.startswith(self._drop_prefix):
                self._drop -= 1
                return
        self._write(text.encode())

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                fd = self._master
            if fd < 0:
                time.sleep(self._poll_s)
                data = b""
            else:
                try:
                    ready, _, _ = select.select([fd], [], [], self._poll_s)
                    data = os.read(fd, 4096) if ready else b""
                except (BlockingIOError, InterruptedError):
                    data = b""
                except (OSError, ValueError):  # closed under us by pull_cable(close=True)
                    data = b""
            with self._lock:
                if not self._connected:
                    data = b""  # the cable is out: nothing reaches the board
                before = (self.protocol.left, self.protocol.right)
                replies = []
                # Bytes first, then the watchdog: the board's loop takes microseconds, so a line
                # that is already here arrived in time. Ticking first would let a fake starved of
                # CPU (a busy simulator in the same process) trip on heartbeats it has received.
                for b in data:
                    if b == 0x0A:
                        self.received.append(self._rx_line.decode("ascii", "replace"))
                        self._rx_line.clear()
                    elif b != 0x0D:
                        self._rx_line.append(b)
                    r = self.protocol.on_byte(b, self._now_ms())
                    if r:
                        replies.append(r)
                notice = self.protocol.tick(self._now_ms())
                if notice:
                    replies.append(notice)
                after = (self.protocol.left, self.protocol.right)
                now = time.monotonic()
                due = [d for d in self._delayed if d[0] <= now]
                self._delayed = [d for d in self._delayed if d[0] > now]
                for _, payload in due:
                    if self._master >= 0:
                        self._write_locked(payload)
            for r in replies:
                self._reply(r)
            if after != before:
                self._notify_valves(after)


_MODES = ("BOOT", "RUN", "SAFE")


def _serve_in_process(safe_state, watchdog_ms, link_path, shared, conn) -> None:
    from diffusion_policy.env.real.process_utils import die_with_parent

    def exit_on_sigterm(*_):
        raise SystemExit(0)

    die_with_parent()
    signal.signal(signal.SIGTERM, exit_on_sigterm)
    fake = FakeArduino(safe_state, watchdog_ms, link_path=link_path)
    try:
        fake.start()
        conn.send(fake.port)
        while True:
            shared[0], shared[1] = fake.valves()
            shared[2], shared[3] = _MODES.index(fake.mode), fake.trips
            if not conn.poll(0.002):
                continue
            name, args = conn.recv()
            if name == "stop":
                break
            getattr(fake, name)(*args)
            conn.send("ok")
    except (EOFError, OSError, SystemExit, KeyboardInterrupt):
        pass  # the parent has gone or asked us to stop
    finally:
        fake.stop()


class FakeArduinoProcess:
    """``FakeArduino`` in its own process, so a simulator holding the GIL in the caller's process
    cannot delay the board's replies. Same hooks (synchronous: applied when they return); valve
    outputs, mode and trips are read from shared memory, fresh within ~2 ms. Dies with its parent.
    """

    def __init__(self, safe_state: str = "HOLD", watchdog_ms: int = 500,
                 link_path: str | os.PathLike | None = None, start_timeout_s: float = 20.0):
        JawProtocol(safe_state, watchdog_ms)  # validate here, in the caller
        ctx = mp.get_context("spawn")  # never fork a process that may already run threads
        self._shared = ctx.RawArray("i", 4)
        self._conn, child_conn = ctx.Pipe()
        self._proc = ctx.Process(target=_serve_in_process, name="fake-arduino", daemon=True,
                                 args=(safe_state, watchdog_ms,
                                       None if link_path is None else str(link_path),
                                       self._shared, child_conn))
        self._lock = threading.Lock()
        self._start_timeout_s = start_timeout_s
        self.port = ""

    def start(self) -> "FakeArduinoProcess":
        if not self._proc.is_alive() and self._proc.exitcode is None:
            self._proc.start()
            if not self._conn.poll(self._start_timeout_s):
                self._proc.terminate()
                raise RuntimeError("fake jaw board process did not start in "
                                   f"{self._start_timeout_s} s")
            self.port = self._conn.recv()
        return self

    def stop(self) -> None:
        if self._proc.is_alive():
            with self._lock:
                try:
                    self._conn.send(("stop", ()))
                except (OSError, BrokenPipeError):
                    pass
            self._proc.join(3.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(2.0)

    def __enter__(self) -> "FakeArduinoProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _call(self, name: str, *args) -> None:
        with self._lock:
            self._conn.send((name, args))
            if not self._conn.poll(5.0):
                raise RuntimeError(f"fake jaw board process did not answer {name}()")
            self._conn.recv()

    def pull_cable(self, close: bool = False) -> None:
        self._call("pull_cable", close)

    def plug_cable(self) -> None:
        self._call("plug_cable")

    def drop_replies(self, n: int, prefix: str = "") -> None:
        self._call("drop_replies", n, prefix)

    def reboot(self) -> None:
        self._call("reboot")

    def valves(self) -> tuple[int, int]:
        return int(self._shared[0]), int(self._shared[1])

    @property
    def mode(self) -> str:
        return _MODES[self._shared[2]]

    @property
    def trips(self) -> int:
        return int(self._shared[3])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="Serve a fake jaw-valve board (firmware protocol v1) on a pseudo-terminal "
                    "until Ctrl-C or SIGTERM; prints the port to open.")
    parser.add_argument("--safe-state", choices=SAFE_STATES, default="HOLD",
                        help="valve state when the watchdog trips (default: HOLD)")
    parser.add_argument("--watchdog-ms", type=int, default=500,
                        help="host silence that trips the watchdog (default: 500)")
    parser.add_argument("--link", default=None,
                        help="also keep a symlink to the pty at this path")
    args = parser.parse_args(argv)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    with FakeArduino(args.safe_state, args.watchdog_ms, link_path=args.link) as fake:
        print(fake.port, flush=True)
        try:
            while not done.wait(0.2):
                pass
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
