"""Command-line entry points (``train``, ``eval_sim``, ``eval_real``, ``demo_real``,
``generate_sim_demos``, ``aggregate_runs``); the top-level scripts of a checkout call them."""
from __future__ import annotations

import argparse


def check_episode_args(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """The arguments the simulated-episode scripts share, checked and parsed in place: ``--n``
    (at least 1), ``--exemplars`` (comma-separated, not empty) and ``--cameras`` (comma-separated
    RGB keys; '' or 'none' for no camera; left alone when None)."""
    from diffusion_policy.env.base import RGB_KEYS

    if args.n < 1:
        p.error("--n must be at least 1")
    args.exemplars = [e.strip() for e in args.exemplars.split(",") if e.strip()]
    if not args.exemplars:
        p.error("--exemplars is empty; give e.g. chi_1,chi_2,chi_3")
    if args.cameras is not None:
        cams = [c.strip() for c in args.cameras.split(",") if c.strip()]
        args.cameras = [] if cams in ([], ["none"]) else cams
        unknown = [c for c in args.cameras if c not in RGB_KEYS]
        if unknown:
            p.error(f"--cameras: unknown camera(s) {unknown}; choose from {', '.join(RGB_KEYS)}")
