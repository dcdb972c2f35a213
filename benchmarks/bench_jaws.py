"""Jaw link timing over a pty: command round trip, link-loss detection and reconnection.

Prints the acknowledged ``set()`` round trip (p50/p99/max) between the real driver and the fake
board, the time from a silent cable pull to ``LINK_LOST`` and to the board's watchdog trip, and
the time from re-plugging to a usable link. A real Uno R4 adds its USB latency (about 1 ms per
direction at full speed) to the round trip.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from tqdm import tqdm

from diffusion_policy.env.real.fake_arduino import FakeArduino
from diffusion_policy.env.real.jaws import SerialJaws


def _wait(predicate, timeout_s: float) -> float:
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout_s:
            return float("nan")
        time.sleep(0.001)
    return time.monotonic() - t0


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-commands", type=int, default=500, help="jaw commands to time")
    parser.add_argument("--n-pulls", type=int, default=3, help="cable pulls to time")
    args = parser.parse_args(argv)

    with FakeArduino() as fake, SerialJaws(fake.port) as jaws:
        rtt, failed = [], 0
        for i in tqdm(range(args.n_commands), desc="set() round trips"):
            t0 = time.perf_counter()
            ok = jaws.set(i % 2, (i // 2) % 2)
            rtt.append(time.perf_counter() - t0)
            failed += not ok
        rtt_ms = np.array(rtt) * 1e3
        lost, tripped, back = [], [], []
        for _ in tqdm(range(args.n_pulls), desc="cable pulls"):
            assert jaws.set(1, 1)
            fake.pull_cable()
            t0 = time.monotonic()
            lost.append(_wait(lambda: not jaws.state().link_ok, 5.0))
            tripped.append(_wait(lambda: fake.mode == "SAFE", 5.0) + lost[-1])
            fake.plug_cable()
            back.append(_wait(lambda: jaws.state().link_ok, 5.0))
            jaws.clear_faults()
        print(f"set() round trip over a pty, {args.n_commands} commands: "
              f"p50 {np.percentile(rtt_ms, 50):.2f} ms, p99 {np.percentile(rtt_ms, 99):.2f} ms, "
              f"max {rtt_ms.max():.2f} ms, unacknowledged {failed}")
        print(f"silent cable pull -> LINK_LOST {1e3 * np.nanmean(lost):.0f} ms "
              f"(link_timeout_s {jaws.link_timeout_s}); board watchdog trip "
              f"{1e3 * np.nanmean(tripped):.0f} ms (wd_ms {jaws.banner['wd_ms']}, HOLD kept "
              f"valves {fake.valves()}); re-plug -> link up {1e3 * np.nanmean(back):.0f} ms")


if __name__ == "__main__":
    main()
