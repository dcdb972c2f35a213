"""Record SpaceMouse demonstrations on the real cell: ``python demo_real.py [overrides]``.

The same command as ``chicgrasp-demo-real`` (installed with the package); the code and its
documentation live in ``diffusion_policy/scripts/demo_real.py``.
"""
from diffusion_policy.scripts.demo_real import main

if __name__ == "__main__":
    main()
