"""Evaluate a checkpoint (or the scripted expert) in the simulated cell: ``python eval_sim.py --help``.

The same command as ``chicgrasp-eval-sim`` (installed with the package); the code and its
documentation live in ``diffusion_policy/scripts/eval_sim.py``.
"""
import sys

from diffusion_policy.scripts.eval_sim import main

if __name__ == "__main__":
    sys.exit(main())
