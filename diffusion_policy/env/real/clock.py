"""The real stack's one clock: ``time.monotonic`` (CLOCK_MONOTONIC), in seconds.

Every timestamp that crosses a process boundary in the real cell (camera frames, robot state,
scheduled targets, jaw reports) is on this clock: it is system-wide on Linux, so device processes
agree on it, and NTP never steps it (a wall-clock step would make every scheduled target stale at
once, or hold the arm for the size of the step). Wall-clock time appears only in what people read
(an episode's date, a log line).
"""
from __future__ import annotations

import time

now_s = time.monotonic


def wall_to_monotonic(t_wall_s: float) -> float:
    """A wall-clock stamp (e.g. a RealSense global-time frame) on the monotonic clock."""
    return float(t_wall_s) - (time.time() - time.monotonic())
