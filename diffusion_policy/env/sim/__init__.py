"""Simulated ChicGrasp cell (robosuite 1.5 / MuJoCo): models, task env and the Cell implementation.

``make_sim_cell(cfg)`` is the entry point; see ``cell.py`` for the protocol semantics.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen; must precede the first mujoco import
# Mesa's llvmpipe renders with one thread per core; with one simulator process per core (demo
# generation, eval) those threads only fight each other: one thread each is 2-3x faster here.
os.environ.setdefault("LP_NUM_THREADS", "1")

import logging  # noqa: E402

# robosuite warns at import about things this package does not use (a private macro file, the
# optional robosuite_models robots, mink's whole-body IK for GR1): every command would print five
# lines a user can do nothing about. Drop exactly those; every other robosuite warning still shows.
# CHICGRASP_ROBOSUITE_IMPORT_WARNINGS=1 shows them too.
_ROBOSUITE_IMPORT_NOISE = ("No private macro file found", "It is recommended to use a private macro file",
                           "To setup, run: python", "Could not import robosuite_models",
                           "Could not load the mink-based whole-body IK")


def _not_import_noise(record: logging.LogRecord) -> bool:
    return not str(record.msg).startswith(_ROBOSUITE_IMPORT_NOISE)


if os.environ.get("CHICGRASP_ROBOSUITE_IMPORT_WARNINGS", "") not in ("1", "true", "yes"):
    _robosuite_log = logging.getLogger("robosuite_logs")  # robosuite.utils.log_utils' logger
    if _not_import_noise not in _robosuite_log.filters:
        _robosuite_log.addFilter(_not_import_noise)

from diffusion_policy.common.preload import preload_torch_extensions  # noqa: E402

preload_torch_extensions()  # before any cell can create an EGL context (see common/preload.py)

from .carcass import CarcassSpec, list_exemplars, load_exemplar  # noqa: E402
from .cell import CAMERA_KEYS, ChicGraspSimCell, SimCellConfig, make_sim_cell  # noqa: E402

__all__ = ["CAMERA_KEYS", "CarcassSpec", "ChicGraspSimCell", "SimCellConfig", "list_exemplars",
           "load_exemplar", "make_sim_cell"]
