"""Train a ChicGrasp policy: ``python train.py --config-name=train_diffusion_unet_image [overrides]``.

Hydra composes ``config/<config-name>.yaml`` (a policy group + a task + training settings) and the
one training workspace runs it into ``data/outputs/<date>/<time>_<name>_<task>``. Continue a run
with ``training.resume=true hydra.run.dir=<that run dir>``. Sweeps: ``python train.py -m ...
training.seed=0,1,2``. Bad config or data stop with one line naming the key and the fix.
"""
from __future__ import annotations

import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from diffusion_policy import CONFIG_DIR
from diffusion_policy.workspace.distributed import LaunchError, make_workspace, prepare_launch_args
from diffusion_policy.workspace.train_workspace import user_error_types


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="train_diffusion_unet_image")
def main(cfg: DictConfig) -> dict:
    OmegaConf.resolve(cfg)  # fixes ${now:...} and friends once, so the checkpoint holds values
    output_dir = HydraConfig.get().runtime.output_dir
    try:
        return make_workspace(cfg, output_dir=output_dir).run()
    except user_error_types() as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        raise SystemExit(2)


def cli() -> None:
    """``train.py`` / ``chicgrasp-train``: Hydra reads ``sys.argv``."""
    try:  # under accelerate launch / torchrun: one explicit run dir for every rank
        sys.argv[1:] = prepare_launch_args(sys.argv[1:])
    except LaunchError as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        raise SystemExit(2)
    main()


if __name__ == "__main__":
    cli()
