"""Teleoperation input for demonstrations: a 3Dconnexion SpaceMouse (pyspacemouse 2.x) or a script.

The operator's device gives a base-frame velocity (translation only: the tool stays top-down) and
jaw targets: each button's rising edge toggles one jaw. Devices are read in their own thread and
``get()`` only copies the latest command, so a control loop never waits on USB. On a read error the
command's velocity drops to zero and ``ok`` turns False: a lost device must not keep the arm moving.

Device axes are pyspacemouse's ``AxisConvention.HID_Z_UP`` (right-handed, z up), as the operator
at the device sees them: +x the cap pushed right, +y pushed away from the operator (toward the
screen), +z pulled up. (The raw USB HID report has +y toward the operator and +z down; the library
flips both.) ``TeleopMapping.axes`` says which device axis drives each robot base axis.
"""
from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

log = logging.getLogger(__name__)

HID_HINT = ("install the HID library (Debian: apt-get install libhidapi-hidraw0) and allow access "
            "to /dev/hidraw* (udev rule for 3Dconnexion, vendor 256f or 046d)")


class TeleopError(RuntimeError):
    """No teleop device, or a bad teleop script."""


@dataclass(frozen=True)
class TeleopCommand:
    """What the operator asks for now: ``v_xyz_mps`` (3,) base-frame velocity, ``jaws`` the toggled
    jaw targets ``(g_L, g_R)`` (1 = closed), ``buttons`` the raw levels, ``ok`` False after a device
    fault (velocity then zero), ``t_s`` the reading's time on the reader's clock (monotonic)."""

    t_s: float
    v_xyz_mps: np.ndarray
    jaws: tuple[int, int]
    buttons: tuple[int, ...] = ()
    ok: bool = True


@runtime_checkable
class TeleopDevice(Protocol):
    """``start()``/``stop()`` (context manager too), ``get() -> TeleopCommand`` (the latest, never
    blocks), ``reset(jaws)`` (set the toggled jaw targets, e.g. open at the start of an episode)."""

    def start(self) -> "TeleopDevice": ...

    def stop(self) -> None: ...

    def get(self) -> TeleopCommand: ...

    def reset(self, jaws: tuple[int, int] = (0, 0)) -> None: ...


BASE_AXES = ("x", "y", "z")
# Robot base axis <- signed device axis, for an operator facing the robot across the table, i.e.
# looking along base -x: cap away (toward the robot) -> base -x, cap right -> base +y, up -> +z.
DEFAULT_AXES = {"x": "-y", "y": "+x", "z": "+z"}
ROTATION_MODES = ("locked",)
_AXES_FIX = ('give each base axis x, y, z exactly once as a sign and a device axis, no device axis '
             'twice, e.g. {x: "-y", y: "+x", z: "+z"} (base +x = device -y)')


def axes_matrix(axes: Mapping[str, str]) -> np.ndarray:
    """``{base axis: "<sign><device axis>"}`` -> the 3x3 signed permutation taking device axes to
    base axes (``v_base = M @ v_device``); a bad mapping is a one-line ``ValueError``."""
    shown = dict(axes.items()) if hasattr(axes, "items") else axes
    if not hasattr(axes, "items") or sorted(str(k) for k in axes.keys()) != list(BASE_AXES):
        raise ValueError(f"teleop.axes={shown!r}: {_AXES_FIX}")
    m = np.zeros((3, 3))
    used = set()
    for base, spec in axes.items():
        spec = spec.strip() if isinstance(spec, str) else spec
        if not (isinstance(spec, str) and len(spec) == 2 and spec[0] in "+-"
                and spec[1] in BASE_AXES) or spec[1] in used:
            raise ValueError(f"teleop.axes={shown!r}: {_AXES_FIX}")
        used.add(spec[1])
        m[BASE_AXES.index(str(base)), BASE_AXES.index(spec[1])] = 1.0 if spec[0] == "+" else -1.0
    return m


@dataclass
class TeleopMapping:
    """Device deflection ``[-1, 1]^3`` -> base-frame velocity in m/s.

    Each axis below ``deadzone`` reads zero; above it the remainder is rescaled to ``[0, 1]`` so the
    speed is continuous at the edge, then ``max_speed_mps`` is full deflection. ``axes`` maps device
    axes (see the module docstring) to base axes: ``{"x": "-y"}`` reads "base +x is device -y".
    ``rotation`` is ``"locked"``, the only mode: the action has no rotation (the tool stays
    top-down), so the cap's roll, pitch and yaw are never read. ``device_to_base`` is the matrix
    ``axes`` stands for.
    """

    deadzone: float = 0.1
    max_speed_mps: float = 0.1
    axes: Mapping[str, str] = field(default_factory=lambda: dict(DEFAULT_AXES))
    rotation: str = "locked"
    device_to_base: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        if not 0.0 <= self.deadzone < 1.0:
            raise ValueError(f"teleop.deadzone={self.deadzone}: use a fraction in [0, 1)")
        if not (self.max_speed_mps > 0 and math.isfinite(self.max_speed_mps)):
            raise ValueError(f"teleop.max_speed_mps={self.max_speed_mps}: give a positive speed "
                             "in m/s (0.05 to 0.1 for a first session)")
        if self.rotation not in ROTATION_MODES:
            raise ValueError(f"teleop.rotation={self.rotation!r}: use locked (the action has no "
                             "rotation: the tool stays top-down)")
        self.device_to_base = axes_matrix(self.axes)
        self.axes = {b: str(self.axes[b]).strip() for b in BASE_AXES}

    def velocity(self, xyz: Sequence[float]) -> np.ndarray:
        """Base-frame velocity (m/s) for the device's translation deflection ``(x, y, z)``."""
        a = np.clip(np.nan_to_num(np.asarray(xyz, dtype=np.float64), nan=0.0), -1.0, 1.0)
        mag = np.maximum(np.abs(a) - self.deadzone, 0.0) / (1.0 - self.deadzone)
        return self.device_to_base @ (np.sign(a) * mag) * self.max_speed_mps


class JawToggler:
    """The rising edge of button ``button_for_jaw[i]`` toggles jaw ``i``; holding does nothing."""

    def __init__(self, button_for_jaw: Sequence[int] = (0, 1), jaws: tuple[int, int] = (0, 0)):
        try:
            self.button_for_jaw = tuple(int(b) for b in button_for_jaw)
        except (TypeError, ValueError):
            self.button_for_jaw = ()
        if len(self.button_for_jaw) != 2 or min(self.button_for_jaw) < 0:
            raise ValueError(f"teleop.button_for_jaw={button_for_jaw!r}: give two button "
                             "indices, left jaw then right jaw, e.g. [0, 1]")
        self.jaws = (int(jaws[0]), int(jaws[1]))
        self._previous = [0, 0]

    def reset(self, jaws: tuple[int, int] = (0, 0)) -> None:
        self.jaws = (int(jaws[0]), int(jaws[1]))

    def update(self, buttons: Sequence[int]) -> tuple[int, int]:
        jaws = list(self.jaws)
        for i, b in enumerate(self.button_for_jaw):
            level = 1 if b < len(buttons) and buttons[b] else 0
            if level and not self._previous[i]:
                jaws[i] = 1 - jaws[i]
            self._previous[i] = level
        self.jaws = (jaws[0], jaws[1])
        return self.jaws


class SpaceMouseTeleop:
    """A SpaceMouse read by pyspacemouse 2.x in a background thread.

    Args:
        mapping: deadzone, speed, axes and rotation (see ``TeleopMapping``).
        button_for_jaw: button indices toggling the left and right jaw (SpaceMouse Compact and
            Wireless: 0 = left button, 1 = right button).
        device_name: a pyspacemouse device name (``"SpaceMouseCompact"``); ``None``: the first.
        path: open by ``/dev/hidraw*`` path instead.
        device: an already opened ``pyspacemouse.SpaceMouseDevice`` in the ``HID_Z_UP``
            convention (tests build one over a fake HID object); the other open arguments are
            then ignored.
        poll_hz: read rate; the SpaceMouse reports at up to ~120 Hz and each poll drains every
            report waiting, so a faster poll only cuts latency.
    """

    def __init__(self, mapping: TeleopMapping | None = None, button_for_jaw: Sequence[int] = (0, 1),
                 device_name: str | None = None, path: str | None = None, device: Any = None,
                 poll_hz: float = 250.0, clock: Callable[[], float] = time.monotonic):
        self.mapping = mapping or TeleopMapping()
        self.toggler = JawToggler(button_for_jaw)
        self.device_name, self.path, self.device = device_name, path, device
        if not (poll_hz > 0 and math.isfinite(poll_hz)):
            raise ValueError(f"teleop.poll_hz={poll_hz}: give a positive rate in Hz, e.g. 250")
        self.poll_s = 1.0 / poll_hz
        self.clock = clock
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._command = TeleopCommand(clock(), np.zeros(3), (0, 0))

    def start(self) -> "SpaceMouseTeleop":
        if self._thread is not None:
            return self
        if self.device is None:
            self.device = self._open()
        self._check_buttons()
        self._stop.clear()
        self._read_once()  # fail here, in the caller's thread, if the device cannot be read
        self._thread = threading.Thread(target=self._run, name="spacemouse", daemon=True)
        self._thread.start()
        return self

    def _open(self):
        try:
            import pyspacemouse
            from pyspacemouse import AxisConvention
        except (ImportError, OSError, AttributeError) as e:  # easyhid loads libhidapi on import
            raise TeleopError(f"cannot load pyspacemouse ({e}): pip install pyspacemouse, and "
                              f"{HID_HINT}") from e
        known = pyspacemouse.get_device_specs()
        if self.device_name is not None and self.device_name not in known:
            raise TeleopError(f"teleop.device_name={self.device_name!r}: use one of "
                              f"{', '.join(known)}, or null for the first one found")
        try:
            # HID_Z_UP is the frame TeleopMapping.axes is written in (see the module docstring)
            if self.path is not None:
                return pyspacemouse.open_by_path(self.path, axis_convention=AxisConvention.HID_Z_UP)
            return pyspacemouse.open(device=self.device_name,
                                     axis_convention=AxisConvention.HID_Z_UP)
        except (RuntimeError, ValueError, FileNotFoundError, OSError, AttributeError) as e:
            raise TeleopError(f"cannot open a SpaceMouse ({e}): plug it in, or {HID_HINT}") from e

    def _check_buttons(self) -> None:
        """A jaw button the device does not have would silently never toggle: refuse it."""
        info = getattr(self.device, "info", None)
        n = len(getattr(info, "button_specs", ()) or ())
        if n and max(self.toggler.button_for_jaw) >= n:
            name = getattr(info, "name", "SpaceMouse")
            self.stop()
            raise TeleopError(f"teleop.button_for_jaw={list(self.toggler.button_for_jaw)}: the "
                              f"{name} has {n} buttons, give indices 0..{n - 1}")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        if self.device is not None:
            try:
                self.device.close()
            except Exception:  # noqa: BLE001 - a device unplugged mid-session may fail to close
                pass
        with self._lock:
            c = self._command
            self._command = TeleopCommand(self.clock(), np.zeros(3), c.jaws, c.buttons, ok=False)

    def __enter__(self) -> "SpaceMouseTeleop":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def get(self) -> TeleopCommand:
        with self._lock:
            return self._command

    def reset(self, jaws: tuple[int, int] = (0, 0)) -> None:
        with self._lock:
            self.toggler.reset(jaws)
            c = self._command
            self._command = TeleopCommand(c.t_s, c.v_xyz_mps, self.toggler.jaws, c.buttons, c.ok)

    def _read_once(self) -> None:
        """Drain the reports waiting (one per ``read()``), toggling on each, so no lag builds up
        and a short press between two polls still counts."""
        t_report = None
        for _ in range(32):
            state = self.device.read()
            if state.t == t_report:  # nothing new arrived
                break
            t_report = state.t
            buttons = tuple(int(b) for b in state.buttons)
            # rotation is locked: roll, pitch and yaw are never read, whatever the cap does
            v = self.mapping.velocity((state.x, state.y, state.z))
            with self._lock:
                jaws = self.toggler.update(buttons)
                self._command = TeleopCommand(self.clock(), v, jaws, buttons)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._read_once()
            except Exception as e:  # noqa: BLE001 - any HID failure: stop the arm, report
                log.error("SpaceMouse read failed (%s): velocity set to zero", e)
                with self._lock:
                    c = self._command
                    self._command = TeleopCommand(self.clock(), np.zeros(3), c.jaws, c.buttons,
                                                  ok=False)
                return
            self._stop.wait(self.poll_s)


class ScriptedTeleop:
    """Replays ``(t_s, v_xyz_mps, buttons)`` steps (times from ``start()``) for tests and demos.

    Each step holds until the next. The last step marks the end: from its time on the velocity is
    zero and ``done`` is True (its buttons still count). Buttons go through the same rising-edge
    toggler as the SpaceMouse, step by step, so a press
    lasting one step is never missed however rarely ``get()`` is called.
    """

    def __init__(self, script: Sequence[tuple[float, Sequence[float], Sequence[int]]],
                 button_for_jaw: Sequence[int] = (0, 1),
                 clock: Callable[[], float] = time.monotonic, source: str = "script"):
        self.steps = [self._check_step(i, s, source) for i, s in enumerate(script)]
        if not self.steps:
            raise TeleopError(f"{source}: the teleop script has no steps")
        times = [s[0] for s in self.steps]
        if any(b < a for a, b in zip(times, times[1:])):
            raise TeleopError(f"{source}: step times must not decrease")
        self.toggler = JawToggler(button_for_jaw)
        self.clock = clock
        self._t0: float | None = None
        self._next = 0
        self._current = (np.zeros(3), tuple(int(b) for b in self.steps[0][2]))
        self._lock = threading.Lock()

    @staticmethod
    def _check_step(i: int, step, source: str):
        try:
            t, v, buttons = step
            v = np.asarray(v, dtype=np.float64).reshape(3)
            buttons = tuple(int(b) for b in buttons)
            if not np.all(np.isfinite(v)):
                raise ValueError("non-finite velocity")
            return float(t), v, buttons
        except (TypeError, ValueError) as e:
            raise TeleopError(f"{source}: step {i} must be [t_s, [vx, vy, vz], [buttons...]] "
                              f"({e})") from e

    @classmethod
    def from_file(cls, path: str | Path, **kwargs) -> "ScriptedTeleop":
        """Load a JSON list of ``[t_s, [vx, vy, vz], [b0, b1]]`` (or ``{"t", "v", "buttons"}``)."""
        path = Path(path)
        try:
            raw = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise TeleopError(f"{path}: cannot read the teleop script ({e})") from e
        steps = [(s["t"], s["v"], s.get("buttons", ())) if isinstance(s, dict) else s for s in raw]
        return cls(steps, source=str(path), **kwargs)

    def start(self) -> "ScriptedTeleop":
        self._t0 = self.clock()
        return self

    def stop(self) -> None:
        pass

    def __enter__(self) -> "ScriptedTeleop":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def done(self) -> bool:
        self.get()
        return self._next >= len(self.steps)

    def reset(self, jaws: tuple[int, int] = (0, 0)) -> None:
        with self._lock:
            self.toggler.reset(jaws)

    def get(self) -> TeleopCommand:
        with self._lock:
            now = self.clock()
            if self._t0 is None:
                self._t0 = now
            elapsed = now - self._t0
            while self._next < len(self.steps) and self.steps[self._next][0] <= elapsed:
                _, v, buttons = self.steps[self._next]
                self.toggler.update(buttons)
                self._current = (v, buttons)
                self._next += 1
            v, buttons = self._current
            if self._next >= len(self.steps):
                v = np.zeros(3)
            return TeleopCommand(now, v.copy(), self.toggler.jaws, buttons)
