"""Operator-session plumbing shared by demo_real.py and eval_real.py.

Turns SIGTERM and SIGHUP (the SSH connection dropped) into the same clean shutdown as Ctrl-C,
opens the key source and teleop device a config names, prints a one-line live status that survives
its terminal going away, and shows a preview window only where a display exists. Nothing here
touches a device directly.
"""
from __future__ import annotations

import errno
import json
import os
import signal
import sys
import termios
import time
from pathlib import Path

import numpy as np

SHUTDOWN_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


def shutdown_signals_as_keyboard_interrupt(signals=SHUTDOWN_SIGNALS) -> None:
    """SIGTERM and SIGHUP unwind like Ctrl-C, so ``finally`` blocks stop every device process.

    SIGHUP is what a dropped SSH connection sends; the terminal is gone by then, so stdout and
    stderr are pointed at /dev/null first (see ``detach_dead_terminal``) and the shutdown's own
    messages cannot fail. Once one arrives the others are ignored: one shutdown is enough.
    """
    def handler(signum, frame):
        for s in signals:
            signal.signal(s, signal.SIG_IGN)
        if signum == signal.SIGHUP:
            detach_dead_terminal()
        raise KeyboardInterrupt(signal.Signals(signum).name)

    for s in signals:
        signal.signal(s, handler)


# The old name: it said SIGTERM only. Kept for the scripts that still call it.
sigterm_as_keyboard_interrupt = shutdown_signals_as_keyboard_interrupt


def _hung_up(fd: int) -> bool:
    """A terminal whose other side has gone answers EIO (a pipe, file or live tty does not)."""
    try:
        termios.tcgetattr(fd)
    except termios.error as e:
        return bool(e.args) and e.args[0] == errno.EIO
    except (OSError, ValueError):
        return False
    return False


def _to_devnull(fd: int) -> bool:
    try:
        null = os.open(os.devnull, os.O_WRONLY)
    except OSError:
        return False
    try:
        os.dup2(null, fd)
        return True
    except OSError:
        return False
    finally:
        os.close(null)


def detach_dead_terminal(fds=(1, 2)) -> list[int]:
    """Point each of ``fds`` that is a hung-up terminal at /dev/null; returns those redirected.

    Every later write to a hung-up terminal raises EIO, and Python's own flush of stdout/stderr
    at exit would then turn a clean exit into status 120; /dev/null takes the same writes and
    drops them. A live terminal, a pipe or a file is left alone.
    """
    return [fd for fd in fds if _hung_up(fd) and _to_devnull(fd)]


def _load_json(path, what: str):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"error: {what}: cannot read {path} ({e}); give a JSON file") from None


def open_keys(cfg):
    """The operator's key source from config ``keyboard`` (kind auto|terminal|display|script)."""
    from diffusion_policy.env.real.keyboard import ScriptedKeys, open_keyboard

    if cfg.kind == "script":
        if not cfg.script:
            raise SystemExit("error: keyboard.kind=script needs keyboard.script=<file.json> "
                             "([[t_s, \"keys\"], ...])")
        return ScriptedKeys([tuple(x) for x in _load_json(cfg.script, "keyboard.script")])
    return open_keyboard(cfg.kind)


def open_teleop(cfg):
    """The teleop device from config ``teleop`` (spacemouse | script), not started; a bad setting
    exits with one line naming its key. The mapping is checked for a script too, so a dry run
    with ``teleop.device=script`` catches a broken ``teleop.axes`` before the real cell does."""
    from diffusion_policy.env.real.spacemouse import (DEFAULT_AXES, ScriptedTeleop,
                                                      SpaceMouseTeleop, TeleopMapping)

    def get(key, default):
        value = cfg.get(key, default)
        return default if value is None else value

    def number(key, default):
        try:
            return float(get(key, default))
        except (TypeError, ValueError):
            raise ValueError(f"teleop.{key}={cfg.get(key)!r}: give a number") from None

    try:
        mapping = TeleopMapping(deadzone=number("deadzone", 0.1),
                                max_speed_mps=number("max_speed_mps", 0.1),
                                axes=get("axes", DEFAULT_AXES), rotation=get("rotation", "locked"))
        buttons = get("button_for_jaw", (0, 1))
        if cfg.device == "script":
            if not cfg.script:
                raise SystemExit("error: teleop.device=script needs teleop.script=<file.json>")
            return ScriptedTeleop.from_file(cfg.script, button_for_jaw=buttons)
        if cfg.device != "spacemouse":
            raise SystemExit(f"error: teleop.device={cfg.device!r}: use spacemouse or script")
        return SpaceMouseTeleop(mapping, button_for_jaw=buttons,
                                device_name=cfg.get("device_name", None),
                                poll_hz=number("poll_hz", 250.0))
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None


def operator_fix(cell, command, status) -> bool:
    """The operator's ``r`` (recover the latched robot faults) or ``h`` (home slowly) on a real
    cell, told on the status line; True when the arm is ready again."""
    from diffusion_policy.env.real.keyboard import Command

    if command is Command.RECOVER:
        ok, line = cell.recover()
    else:
        status.say("homing slowly ...")
        ok, line = cell.home()
    status.say(line)
    return ok


class StatusLine:
    """A live one-line status on a terminal (``\\r``), plain lines every few seconds otherwise.

    ``say()`` messages also go to ``log_stream`` when one is given, with the wall-clock time. If
    the terminal goes away (SSH dropped: writes raise EIO, or EPIPE on a pipe) the status stops
    writing there for good instead of raising into the shutdown, and the dead descriptor (with
    stdout/stderr if they are the same hung-up terminal) is pointed at /dev/null so no later
    write can fail either; ``log_stream`` keeps getting the messages.
    """

    def __init__(self, every_s: float = 0.5, stream=None, log_stream=None):
        self.stream = stream or sys.stderr
        self.log_stream = log_stream
        try:
            self.tty = self.stream.isatty()
        except (OSError, ValueError):
            self.tty = False
        self.every_s = every_s if self.tty else max(every_s, 5.0)
        self.terminal_gone = False
        self._last = 0.0

    def show(self, text: str, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < self.every_s:
            return
        self._last = now
        self._write("\r\x1b[2K" + text if self.tty else text + "\n")

    def say(self, text: str) -> None:
        """A message on its own line (keeps the status line below it)."""
        self._write(("\r\x1b[2K" if self.tty else "") + text + "\n")
        if self.log_stream is not None:
            try:
                self.log_stream.write(time.strftime("%Y-%m-%d %H:%M:%S ") + text + "\n")
                self.log_stream.flush()
            except (OSError, ValueError):
                self.log_stream = None  # a full disk must not stop the session either

    def _write(self, text: str) -> None:
        if self.terminal_gone:
            return
        try:
            self.stream.write(text)
            self.stream.flush()
        except (BlockingIOError, InterruptedError):
            pass  # a momentarily full terminal: drop this line, the next one follows
        except (OSError, ValueError) as e:  # ValueError: the stream was closed
            self._gone(e)

    def _gone(self, error: Exception) -> None:
        self.terminal_gone = True
        fds = []
        if isinstance(error, OSError) and error.errno in (errno.EIO, errno.EPIPE, errno.ENXIO):
            try:
                fds.append(self.stream.fileno())
            except (OSError, ValueError, AttributeError):
                pass
        for fd in fds:  # dead for good: the bytes still buffered in the stream go nowhere
            _to_devnull(fd)
        detach_dead_terminal()
        try:
            self.stream.flush()
        except (OSError, ValueError):
            pass


class Preview:
    """Camera tiles in a window, only when a display exists and OpenCV has a GUI."""

    def __init__(self, mode: str = "auto"):
        self.enabled = mode != "off" and bool(os.environ.get("DISPLAY")
                                              or os.environ.get("WAYLAND_DISPLAY"))
        self._cv2 = None
        if self.enabled:
            try:
                import cv2
                cv2.namedWindow("chicgrasp", cv2.WINDOW_NORMAL)
                self._cv2 = cv2
            except Exception:  # headless OpenCV build: no window, no error
                self.enabled = False

    def show(self, obs: dict, keys) -> None:
        if not self.enabled:
            return
        tiles = [obs[k][-1] for k in keys if k in obs]
        if tiles:
            self._cv2.imshow("chicgrasp", np.concatenate(tiles, axis=1)[..., ::-1])
            self._cv2.waitKey(1)

    def close(self) -> None:
        if self.enabled:
            self._cv2.destroyAllWindows()
