"""Suite-wide set-up.

A test run started in the background (``make test &``, some CI runners) inherits SIGINT as
*ignored*, and every process it spawns would too: the Ctrl-C tests would then time out without
anything being wrong. Re-arm Python's default Ctrl-C handler here, so the processes the tests
start see SIGINT as a terminal would deliver it (a handled signal is reset to default on exec).

``reap_process_group``: register a ``Popen`` started with ``start_new_session=True``; if it is still
running when its test ends (a failed or timed-out interrupt test), its whole session is killed, so
no script or worker outlives the test.
"""
import os
import signal

import pytest

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def reap_process_group():
    procs = []
    yield procs.append
    for proc in procs:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(30)
