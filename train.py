"""Train a ChicGrasp policy: ``python train.py --config-name=train_diffusion_unet_image [overrides]``.

The same command as ``chicgrasp-train`` (installed with the package); the code and its
documentation live in ``diffusion_policy/scripts/train.py``.
"""
from diffusion_policy.scripts.train import cli

if __name__ == "__main__":
    cli()
