"""Process plumbing for the real stack: device processes that die with their parent, and pacing.

Every device process calls :func:`die_with_parent` first, so a SIGKILLed parent leaves no orphan
driving a robot, and paces its loop with :class:`Pacer` (sleep, then a short spin: no drift).
"""
from __future__ import annotations

import ctypes
import os
import signal
import time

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
    """Turns SIGTERM/SIGINT into a flag a device loop polls, so it can park its device cleanly."""

    def __init__(self, signals=(signal.SIGTERM, signal.SIGINT)):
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
