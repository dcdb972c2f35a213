"""Simulated ChicGrasp cell (robosuite 1.5 / MuJoCo): models, task env and the Cell implementation.

``make_sim_cell(cfg)`` is the entry point; see ``cell.py`` for the protocol semantics.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen; must precede the first mujoco import
# Mesa's llvmpipe renders with one thread per core; with one simulator process per core (demo
# generation, eval) those threads only fight each other: one thread each is 2-3x faster here.
os.environ.setdefault("LP_NUM_THREADS", "1")

from diffusion_policy.common.preload import preload_torch_extensions  # noqa: E402

preload_torch_extensions()  # before any cell can create an EGL context (see common/preload.py)

from .carcass import CarcassSpec, list_exemplars, load_exemplar  # noqa: E402
from .cell import CAMERA_KEYS, ChicGraspSimCell, SimCellConfig, make_sim_cell  # noqa: E402

__all__ = ["CAMERA_KEYS", "CarcassSpec", "ChicGraspSimCell", "SimCellConfig", "list_exemplars",
           "load_exemplar", "make_sim_cell"]
