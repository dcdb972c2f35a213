"""Operator-session plumbing shared by demo_real.py and eval_real.py.

Turns SIGTERM into the same clean shutdown as Ctrl-C, opens the key source and teleop device a
config names, prints a one-line live status, and shows a preview window only where a display
exists. Nothing here touches a device directly.
"""
from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np


def sigterm_as_keyboard_interrupt() -> None:
    """SIGTERM unwinds like Ctrl-C, so ``finally`` blocks stop every device process."""
    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once is enough
        raise KeyboardInterrupt("SIGTERM")

    signal.signal(signal.SIGTERM, handler)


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
    """The teleop device from config ``teleop`` (spacemouse | script)."""
    from diffusion_policy.env.real.spacemouse import (ScriptedTeleop, SpaceMouseTeleop,
                                                      TeleopMapping)

    if cfg.device == "script":
        if not cfg.script:
            raise SystemExit("error: teleop.device=script needs teleop.script=<file.json>")
        return ScriptedTeleop.from_file(cfg.script)
    if cfg.device != "spacemouse":
        raise SystemExit(f"error: teleop.device={cfg.device!r}: use spacemouse or script")
    return SpaceMouseTeleop(TeleopMapping(deadzone=cfg.deadzone, max_speed_mps=cfg.max_speed_mps),
                            device_name=cfg.device_name)


class StatusLine:
    """A live one-line status on a terminal (``\\r``), plain lines every few seconds otherwise."""

    def __init__(self, every_s: float = 0.5, stream=None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.every_s = every_s if self.tty else max(every_s, 5.0)
        self._last = 0.0

    def show(self, text: str, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < self.every_s:
            return
        self._last = now
        if self.tty:
            self.stream.write("\r\x1b[2K" + text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def say(self, text: str) -> None:
        """A message on its own line (keeps the status line below it)."""
        self.stream.write(("\r\x1b[2K" if self.tty else "") + text + "\n")
        self.stream.flush()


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
