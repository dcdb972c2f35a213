"""Evaluate a trained policy on the real cell: ``python eval_real.py checkpoint=<ckpt> [overrides]``.

The same command as ``chicgrasp-eval-real`` (installed with the package); the code and its
documentation live in ``diffusion_policy/scripts/eval_real.py``.
"""
from diffusion_policy.scripts.eval_real import main

if __name__ == "__main__":
    main()
