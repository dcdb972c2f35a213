"""Process plumbing for the real stack: device processes that die with their parent, pacing,
optional real-time priority, and logs that a fault repeating at the loop rate cannot flood.

Every device process calls :func:`die_with_parent` first, so a SIGKILLed parent leaves no orphan
driving a robot, and paces its loop with :class:`Pacer` (sleep, then a short spin: no drift).
"""
from __future__ import annotations

import ctypes
import errno
import logging
import os
import signal
import threading
import time
from collections.abc import Callable

_PR_SET_PDEATHSIG = 1


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """Ask Linux to send ``sig`` to this process when its parent dies (no-op elsewhere)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    except OSError:
        pass


class ParentWatch:
    """``alive()`` is False once the process that started us has gone (backs up PDEATHSIG)."""

    def __init__(self, parent_pid: int):
        self.parent_pid = parent_pid

    def alive(self) -> bool:
        return os.getppid() == self.parent_pid


class StopOnSignal:
    """Turns SIGTERM/SIGINT/SIGHUP into a flag a device loop polls, so it can park its device.

    SIGHUP is there because a dropped SSH connection hangs up the whole job, device processes
    included, as Ctrl-C interrupts them all; its default action would kill one mid-motion.
    """

    def __init__(self, signals=(signal.SIGTERM, signal.SIGINT, signal.SIGHUP)):
        self.requested = False
        for s in signals:
            signal.signal(s, self._handler)

    def _handler(self, signum, frame):
        self.requested = True


class Pacer:
    """Fixed-rate loop timing on ``time.monotonic``: ``wait()`` returns at the next period edge.

    Sleeps until ``spin_s`` before the edge, then spins; a late cycle does not shift later edges
    unless it overran a whole period (then the schedule restarts from now: no catch-up burst).
    """

    def __init__(self, period_s: float, spin_s: float = 0.0005):
        if period_s <= 0:
            raise ValueError(f"loop period must be positive, got {period_s}")
        self.period_s = period_s
        self.spin_s = spin_s
        self.next_s = time.monotonic() + period_s
        self.n_overruns = 0

    def wait(self) -> float:
        """Block until the next edge; returns the time it returned (monotonic seconds)."""
        remaining = self.next_s - time.monotonic()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.monotonic() < self.next_s:
            pass
        now = time.monotonic()
        self.next_s += self.period_s
        if now >= self.next_s:  # this cycle overran a whole period: restart the schedule
            self.n_overruns += 1
            self.next_s = now + self.period_s
        return now


RT_PRIORITY_RANGE = (1, 99)  # SCHED_FIFO on Linux
_RT_NOT_PERMITTED = ("not permitted (needs CAP_SYS_NICE or rtprio in /etc/security/limits.conf): "
                     "running at normal priority")


def set_realtime_priority(priority: int) -> str:
    """Run the calling thread (and threads it starts later) under SCHED_FIFO at ``priority``.

    Optional by design: ``0`` means off, and a host that does not allow it (no CAP_SYS_NICE, no
    rtprio limit) keeps the normal scheduler. Returns a one-line account either way and never
    raises for lack of permission; only a priority outside 1..99 (or 0) is an error. CPU affinity
    is left alone: pinning is the host's choice (isolcpus, taskset), not the code's.
    """
    low, high = RT_PRIORITY_RANGE
    if isinstance(priority, bool) or not isinstance(priority, int) or not (
            priority == 0 or low <= priority <= high):
        raise ValueError(f"real-time priority={priority!r}: use {low}..{high} (SCHED_FIFO), or 0 "
                         "for off")
    if priority == 0:
        return "real-time priority off (0): running at normal priority"
    if not hasattr(os, "sched_setscheduler"):
        return "real-time priority not available on this platform: running at normal priority"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as e:
        if e.errno == errno.EPERM:
            return f"real-time priority {priority} {_RT_NOT_PERMITTED}"
        return f"real-time priority {priority} not set ({e.strerror}): running at normal priority"
    return f"real-time priority set: SCHED_FIFO {priority}"


class RateLimitedLog:
    """At most one record per ``interval_s`` per key, on a monotonic clock.

    A fault seen every cycle of a 250 Hz loop would otherwise write 250 lines a second; here the
    first one is logged, the repeats are counted, and the next record after the interval says
    how many were left out ("... (37 more since the last report)"). Keys are shared by ``warn``
    and ``error``. Thread-safe. ``warn``/``error`` return True when they logged.
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic):
        if not interval_s >= 0:
            raise ValueError(f"interval_s={interval_s}: give a non-negative number of seconds")
        self.logger = logger
        self.interval_s = float(interval_s)
        self.clock = clock
        self._last_s: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warn(self, key: str, msg: str, *args) -> bool:
        return self._log(logging.WARNING, key, msg, args)

    warning = warn

    def error(self, key: str, msg: str, *args) -> bool:
        return self._log(logging.ERROR, key, msg, args)

    def suppressed(self, key: str) -> int:
        """Records left out for ``key`` since its last report."""
        with self._lock:
            return self._suppressed.get(key, 0)

    def _log(self, level: int, key: str, msg: str, args: tuple) -> bool:
        now = self.clock()
        with self._lock:
            last = self._last_s.get(key)
            if last is not None and now - last < self.interval_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return False
            self._last_s[key] = now
            n = self._suppressed.pop(key, 0)
        if not self.logger.isEnabledFor(level):
            return True
        text = msg % args if args else msg
        if n:
            text += f" ({n} more since the last report)"
        # stacklevel 3: the record names the caller of warn()/error(), not this module
        self.logger.log(level, "%s", text, stacklevel=3)
        return True
