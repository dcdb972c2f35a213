"""Process plumbing: optional real-time priority against the real kernel scheduler, rate-limited
logging on a controlled clock, and device loops stopping on a hang-up as on Ctrl-C."""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from diffusion_policy.env.real.process_utils import RateLimitedLog, set_realtime_priority

pytestmark = pytest.mark.realtime  # wall-clock deadlines: `make test` runs these alone (pytest.ini)

NOT_PERMITTED = ("not permitted (needs CAP_SYS_NICE or rtprio in /etc/security/limits.conf): "
                 "running at normal priority")
needs_sched = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduler")


@needs_sched
def test_realtime_priority_not_permitted_is_a_message_not_an_error():
    """An unprivileged process (no CAP_SYS_NICE, rtprio limit 0) keeps the normal scheduler and
    gets the one-line account. Run in a child that drops its privileges, so the kernel's own
    EPERM path is what is tested, whoever runs the suite."""
    code = (
        "import json, os, resource\n"
        "from diffusion_policy.env.real.process_utils import set_realtime_priority\n"
        "resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))\n"
        "if os.geteuid() == 0:\n"
        "    try:  # to nobody: a root that turns into another user keeps no capability\n"
        "        os.setgroups([]); os.setgid(65534); os.setuid(65534)\n"
        "    except PermissionError:\n"
        "        raise SystemExit(3)\n"
        "before = os.sched_getaffinity(0)\n"
        "msg = set_realtime_priority(20)\n"
        "print(json.dumps([msg, os.sched_getscheduler(0), os.sched_getaffinity(0) == before]))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    if proc.returncode == 3:
        pytest.skip("cannot drop privileges here (a user namespace without uid 65534)")
    assert proc.returncode == 0, proc.stderr
    msg, policy, same_affinity = json.loads(proc.stdout.splitlines()[-1])
    assert msg == f"real-time priority 20 {NOT_PERMITTED}"
    assert policy == os.SCHED_OTHER and same_affinity


@needs_sched
def test_realtime_priority_in_this_process():
    """Whatever this host allows: either the one-line refusal and the normal scheduler, or
    SCHED_FIFO at the priority asked (then reset). Affinity is never touched. Runs in its own
    thread: the policy belongs to the calling thread, so the test runner's is never changed."""
    result = {}

    def worker():
        before = os.sched_getaffinity(0)
        try:
            result["msg"] = set_realtime_priority(5)
            result["policy"] = os.sched_getscheduler(0)
            result["priority"] = os.sched_getparam(0).sched_priority
        finally:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            result["reset"] = os.sched_getscheduler(0)
            result["same_affinity"] = os.sched_getaffinity(0) == before

    t = threading.Thread(target=worker)
    t.start()
    t.join(10)
    assert result["same_affinity"] and result["reset"] == os.SCHED_OTHER
    if result["msg"] == "real-time priority set: SCHED_FIFO 5":
        assert result["policy"] == os.SCHED_FIFO and result["priority"] == 5
    else:
        assert result["msg"] == f"real-time priority 5 {NOT_PERMITTED}"
        assert result["policy"] == os.SCHED_OTHER
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # this thread was never touched


def test_realtime_priority_off_and_range():
    policy = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    assert set_realtime_priority(0) == "real-time priority off (0): running at normal priority"
    if policy is not None:
        assert os.sched_getscheduler(0) == policy
    for bad in (-1, 100, 1.5, True, "50"):
        with pytest.raises(ValueError, match=r"^real-time priority=.*: use 1\.\.99 \(SCHED_FIFO\), "
                                             r"or 0 for off$"):
            set_realtime_priority(bad)


class FakeClock:
    def __init__(self):
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


def _messages(caplog):
    out = [(r.levelno, r.getMessage()) for r in caplog.records]
    caplog.clear()
    return out


def test_rate_limited_log_once_per_interval_per_key(caplog):
    clock = FakeClock()
    log = RateLimitedLog(logging.getLogger("test.rate"), interval_s=5.0, clock=clock)
    caplog.set_level(logging.INFO, logger="test.rate")

    assert log.warn("link", "jaw link lost on %s", "ttyACM0")
    for i in range(37):  # the same fault every cycle for the next 4.9 s
        clock.now_s += 0.13
        assert not log.warn("link", "jaw link lost on %s", "ttyACM0")
    assert log.suppressed("link") == 37
    assert log.error("camera", "camera %s stalled", "left_rgb")  # another key: its own budget
    assert _messages(caplog) == [(logging.WARNING, "jaw link lost on ttyACM0"),
                                 (logging.ERROR, "camera left_rgb stalled")]

    clock.now_s = 1000.0 + 5.0  # one interval after the first report
    assert log.warn("link", "jaw link lost on %s", "ttyACM1")
    assert _messages(caplog) == [(logging.WARNING,
                                  "jaw link lost on ttyACM1 (37 more since the last report)")]
    assert log.suppressed("link") == 0
    clock.now_s += 4.999
    assert not log.error("link", "still lost")  # the key is shared by warn and error
    clock.now_s += 100.0
    assert log.error("link", "still lost")
    assert log.warn("camera", "100% of frames late")  # no args: the text is not %-formatted
    clock.now_s += 100.0
    assert log.warn("link", "back")  # nothing suppressed since: no count
    assert _messages(caplog) == [(logging.ERROR, "still lost (1 more since the last report)"),
                                 (logging.WARNING, "100% of frames late"),
                                 (logging.WARNING, "back")]


def test_rate_limited_log_names_the_caller_and_uses_a_monotonic_clock(caplog):
    caplog.set_level(logging.WARNING, logger="test.rate2")
    log = RateLimitedLog(logging.getLogger("test.rate2"), interval_s=1.0)
    assert log.clock is time.monotonic  # durations: never the wall clock, which can jump
    log.warning("k", "from the test")
    (record,) = caplog.records
    assert record.pathname == __file__ and record.funcName == (
        "test_rate_limited_log_names_the_caller_and_uses_a_monotonic_clock")
    with pytest.raises(ValueError, match="interval_s=-1"):
        RateLimitedLog(logging.getLogger("x"), interval_s=-1)


def test_device_loop_stops_on_sighup_as_on_sigterm():
    """A dropped SSH connection hangs up the device processes too: they must park, not die."""
    code = ("import time\n"
            "from diffusion_policy.env.real.process_utils import StopOnSignal\n"
            "stop = StopOnSignal()\n"
            "print('READY', flush=True)\n"
            "deadline = time.monotonic() + 20\n"
            "while not stop.requested and time.monotonic() < deadline:\n"
            "    time.sleep(0.01)\n"
            "print('PARKED' if stop.requested else 'TIMEOUT', flush=True)\n")
    for sig in (signal.SIGHUP, signal.SIGTERM):
        proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "READY"
            proc.send_signal(sig)
            assert proc.stdout.readline().strip() == "PARKED"
            assert proc.wait(timeout=10) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
