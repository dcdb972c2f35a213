"""Operator keys for demo_real.py and eval_real.py that work over SSH and without a display.

The default source reads the controlling terminal in cbreak mode (no Enter needed, no echo) from a
background thread and always restores the terminal: on ``stop()``, on leaving the ``with`` block
(Ctrl-C included, as cbreak keeps Ctrl-C as SIGINT) and at interpreter exit. A terminal that hangs
up (SSH dropped) ends the reading, and restoring it is then skipped without an error. A
display-based listener (pynput) is used only where a display exists and when asked for; a pipe or
a script feeds tests. ``poll()`` never blocks.

The key map lives here and only here (``KEY_HELP`` prints it).
"""
from __future__ import annotations

import atexit
import enum
import os
import select
import sys
import termios
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from diffusion_policy.env.base import FAILURE_REASONS, SIM_ONLY_REASONS


class Command(str, enum.Enum):
    START = "start"  # c: start recording an episode
    STOP_SAVE = "stop_save"  # s: stop and save the episode
    DELETE_REQUEST = "delete_request"  # Backspace: ask to delete the last saved episode
    DELETE_CONFIRM = "delete_confirm"  # y after Backspace: delete it
    DELETE_CANCEL = "delete_cancel"  # any other key after Backspace: keep it
    QUIT = "quit"  # q
    RECOVER = "recover"  # r: recover from a protective stop / latched fault, once the cell is clear
    HOME = "home"  # h: move slowly to the configured home pose
    LABEL = "label"  # evaluation outcome: event.label is "success" or a FAILURE_REASONS entry


KEY_MAP: dict[str, Command] = {
    "c": Command.START,
    "s": Command.STOP_SAVE,
    "q": Command.QUIT,
    "r": Command.RECOVER,
    "h": Command.HOME,
    "\x7f": Command.DELETE_REQUEST,  # Backspace as most terminals send it (DEL)
    "\x08": Command.DELETE_REQUEST,  # Backspace as Ctrl-H terminals send it
}
# Evaluation labels: 1 = success, then one digit (2..9, then 0) per failure reason a real trial can
# have, in FAILURE_REASONS order (the simulator-only ones have no key).
REAL_FAILURE_REASONS = tuple(r for r in FAILURE_REASONS if r not in SIM_ONLY_REASONS)
LABEL_KEYS: dict[str, str] = dict(zip("1234567890", ("success",) + REAL_FAILURE_REASONS))
assert len(LABEL_KEYS) == 1 + len(REAL_FAILURE_REASONS), "more failure reasons than digit keys"

DELETE_PROMPT = "delete the last episode? [y/n]"  # show it on Command.DELETE_REQUEST
KEY_NAMES = {"backspace": "\x7f", "bs": "\x7f"}  # for ScriptedKeys.from_spec

# One line per command key, in the order KEY_HELP prints them.
COMMAND_HELP: dict[Command, tuple[str, str]] = {
    Command.START: ("c", "start"),
    Command.STOP_SAVE: ("s", "stop + save"),
    Command.DELETE_REQUEST: ("Backspace", "delete last episode (y/n)"),
    Command.RECOVER: ("r", "recover from a protective stop (clear the cell first)"),
    Command.HOME: ("h", "home (slow)"),
    Command.QUIT: ("q", "quit"),
}
assert set(COMMAND_HELP) == set(KEY_MAP.values()), "a key in KEY_MAP has no help, or the reverse"

KEY_HELP = "\n".join(
    ["keys: " + " | ".join(f"{k} {text}" for k, text in COMMAND_HELP.values()),
     "trial labels: " + " | ".join(f"{k} {v}" for k, v in LABEL_KEYS.items())])


class KeyboardError(RuntimeError):
    """The requested key source cannot work here (no terminal, no display)."""


@dataclass(frozen=True)
class KeyEvent:
    command: Command
    key: str
    t_s: float
    label: str | None = None


class KeyDecoder:
    """Characters -> commands, with the Backspace confirmation and terminal escape sequences."""

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self.clock = clock
        self._confirming = False
        self._escape = False

    def feed(self, ch: str) -> KeyEvent | None:
        if self._escape:  # swallow "ESC [ ... final" (arrow keys, function keys)
            if ch.isalpha() or ch == "~":
                self._escape = False
            return None
        if ch == "\x1b":
            self._escape = True
            return None
        now = self.clock()
        if self._confirming:
            self._confirming = False
            cmd = Command.DELETE_CONFIRM if ch in ("y", "Y") else Command.DELETE_CANCEL
            return KeyEvent(cmd, ch, now)
        if ch in LABEL_KEYS:
            return KeyEvent(Command.LABEL, ch, now, LABEL_KEYS[ch])
        cmd = KEY_MAP.get(ch.lower() if ch.isalpha() else ch)
        if cmd is None:
            return None
        if cmd is Command.DELETE_REQUEST:
            self._confirming = True
        return KeyEvent(cmd, ch, now)


@runtime_checkable
class KeySource(Protocol):
    """``start()``, ``stop()``, context manager, ``poll() -> list[KeyEvent]`` (never blocks)."""

    def start(self) -> "KeySource": ...

    def stop(self) -> None: ...

    def poll(self) -> list[KeyEvent]: ...


class _QueuedSource:
    def __init__(self, clock: Callable[[], float]):
        self.decoder = KeyDecoder(clock)
        self._events: deque[KeyEvent] = deque()
        self._lock = threading.Lock()

    def _push_chars(self, text: str) -> None:
        for ch in text:
            event = self.decoder.feed(ch)
            if event is not None:
                with self._lock:
                    self._events.append(event)

    def poll(self) -> list[KeyEvent]:
        with self._lock:
            events = list(self._events)
            self._events.clear()
        return events

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class TerminalKeys(_QueuedSource):
    """Keys from a terminal (cbreak, no echo) or, for tests and scripted runs, from a pipe or file.

    ``fd`` defaults to stdin. The terminal settings are saved on ``start()`` and restored on
    ``stop()``, on leaving a ``with`` block and at exit. End of input (a closed pipe) just stops
    reading.
    """

    def __init__(self, fd: int | None = None, clock: Callable[[], float] = time.monotonic):
        super().__init__(clock)
        self.fd = sys.stdin.fileno() if fd is None else fd
        self.is_tty = os.isatty(self.fd)
        self._saved: list | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.eof = False

    def start(self) -> "TerminalKeys":
        if self._thread is not None:
            return self
        if self.is_tty:
            try:
                self._saved = termios.tcgetattr(self.fd)
                atexit.register(self.restore)
                tty.setcbreak(self.fd, termios.TCSANOW)  # keeps ISIG: Ctrl-C still raises
            except (termios.error, OSError) as e:
                self.restore()
                raise KeyboardError(f"the terminal cannot be read ({e}): run from a terminal, or "
                                    "use keyboard.kind=script") from e
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="keyboard", daemon=True)
        self._thread.start()
        return self

    def restore(self) -> None:
        """Put the terminal back as it was (idempotent, never raises)."""
        saved, self._saved = self._saved, None
        if saved is not None:
            atexit.unregister(self.restore)
            try:
                termios.tcsetattr(self.fd, termios.TCSADRAIN, saved)
            except (termios.error, OSError, ValueError):
                pass  # the terminal is gone (SSH dropped, EIO) or closed: nothing to restore

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        self.restore()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.fd], [], [], 0.05)
                if not ready:
                    continue
                data = os.read(self.fd, 64)
            except (OSError, ValueError):  # EIO: the terminal hung up; EBADF: fd closed
                data = b""
            if not data:
                self.eof = True
                return
            self._push_chars(data.decode("utf-8", "replace"))


class DisplayKeys(_QueuedSource):
    """Keys from the desktop session through pynput; needs a display (X11 or Wayland)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        super().__init__(clock)
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise KeyboardError("no display (DISPLAY unset): use the terminal keyboard "
                                "(keyboard=terminal), which also works over SSH")
        self._listener = None

    def start(self) -> "DisplayKeys":
        try:
            from pynput import keyboard
        except ImportError as e:
            raise KeyboardError(f"pynput cannot reach the display ({e}): use keyboard=terminal") \
                from e

        def on_press(key):
            if key == keyboard.Key.backspace:
                self._push_chars("\x7f")
            elif getattr(key, "char", None):
                self._push_chars(key.char)

        self._listener = keyboard.Listener(on_press=on_press)
        self._listener.start()
        return self

    def stop(self) -> None:
        if self._listener is not None:
            self._listener.stop()
            self._listener = None


class ScriptedKeys(_QueuedSource):
    """Replays ``(t_s, keys)`` pairs, times from ``start()`` (tests, scripted demos).

    ``keys`` is one or more characters typed at once, or a name from ``KEY_NAMES``
    (``"backspace"``), so JSON scripts need no control characters.
    """

    def __init__(self, script: Sequence[tuple[float, str]],
                 clock: Callable[[], float] = time.monotonic):
        super().__init__(clock)
        # by time only (a stable sort): keys given for the same instant keep their order
        self.script = sorted(((float(t), KEY_NAMES.get(str(k).lower(), str(k))) for t, k in script),
                             key=lambda step: step[0])
        self.clock = clock
        self._t0: float | None = None
        self._next = 0

    @classmethod
    def from_spec(cls, spec: str, **kwargs) -> "ScriptedKeys":
        """Parse ``"0.5:c 3.0:s 3.5:backspace 3.6:y 4:q"`` (seconds:key, key a character or
        ``backspace``), e.g. from a ``--keys`` command-line option."""
        script = []
        for item in spec.replace(",", " ").split():
            t, sep, key = item.partition(":")
            key = KEY_NAMES.get(key.lower(), key)
            try:
                if not sep or len(key) != 1:
                    raise ValueError(item)
                script.append((float(t), key))
            except ValueError as e:
                raise KeyboardError(f"key script item {item!r}: write seconds:key, e.g. 2.5:s or "
                                    "3:backspace") from e
        return cls(script, **kwargs)

    def start(self) -> "ScriptedKeys":
        self._t0 = self.clock()
        return self

    def stop(self) -> None:
        pass

    @property
    def done(self) -> bool:
        return self._next >= len(self.script)

    def poll(self) -> list[KeyEvent]:
        if self._t0 is None:
            self.start()
        elapsed = self.clock() - self._t0
        while self._next < len(self.script) and self.script[self._next][0] <= elapsed:
            self._push_chars(self.script[self._next][1])
            self._next += 1
        return super().poll()


def open_keyboard(kind: str = "auto", fd: int | None = None) -> KeySource:
    """``terminal`` (stdin, a tty or a pipe), ``display`` (pynput), or ``auto``: the terminal when
    stdin is one, else the display when there is one, else stdin as a pipe. Not started."""
    if kind == "terminal":
        return TerminalKeys(fd)
    if kind == "display":
        return DisplayKeys()
    if kind != "auto":
        raise KeyboardError(f"keyboard={kind!r}: use auto, terminal or display")
    stdin_fd = sys.stdin.fileno() if fd is None else fd
    if os.isatty(stdin_fd):
        return TerminalKeys(stdin_fd)
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return DisplayKeys()
    return TerminalKeys(stdin_fd)
