"""ChicGrasp: imitation learning for lifting chicken carcasses by both legs and rehanging them.

``CONFIG_DIR`` is the Hydra config tree (train/eval/demo configs, policy/task groups, the carcass
exemplars). It ships inside the package, so an installed wheel finds it wherever it runs; in a
checkout the top-level ``config/`` is a link to it.
"""
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent / "config"
