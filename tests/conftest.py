"""Suite-wide set-up.

A test run started in the background (``make test &``, some CI runners) inherits SIGINT as
*ignored*, and every process it spawns would too: the Ctrl-C tests would then time out without
anything being wrong. Re-arm Python's default Ctrl-C handler here, so the processes the tests
start see SIGINT as a terminal would deliver it (a handled signal is reset to default on exec).
"""
import signal

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
