"""ChicGrasp: imitation learning for dual-leg chicken carcass grasping and rehanging."""
from setuptools import find_packages, setup

# Versions are the ones checked to work together on Python 3.11 (see README, "Environment").
# robosuite 1.5.2 breaks on mujoco>=3.10 and pins mink==0.0.5, which needs numpy<2.
INSTALL_REQUIRES = [
    "numpy==1.26.4",
    "torch==2.14.1",
    "torchvision==0.29.1",
    "hydra-core>=1.3,<1.4",
    "omegaconf>=2.3,<2.4",
    "zarr>=3,<4",
    "numcodecs>=0.13",
    # JPEG 2000 image codec of diffusion_policy's real-robot stores (last line built for numpy 1.x)
    "imagecodecs>=2024.1,<2025",
    "diffusers>=0.30",
    "safetensors>=0.4",
    "einops>=0.7",
    "wandb>=0.17",
    "opencv-python-headless>=4.8",
    "robosuite==1.5.2",
    "mujoco>=3.3,<3.10",
    "tqdm>=4.60",
    "matplotlib>=3.7",
    "imageio>=2.30",
    "imageio-ffmpeg>=0.4.9",
    "pyyaml>=6",
    "accelerate>=1.0",
    "hydra-joblib-launcher>=1.2",
    "hydra-submitit-launcher>=1.2",
    # time-optimal timing of the rehang under the UR10e's joint limits (control/trajectory.py)
    "toppra>=0.6.10,<0.7",
]

EXTRAS = {
    "real": [
        "ur-rtde>=1.6,<1.7",
        "pyrealsense2>=2.54",
        "pyspacemouse>=2.0",
        "pyserial>=3.5",
    ],
    # LeRobot v3 dataset export/import (diffusion_policy/dataset/lerobot_io.py): MP4 through
    # PyAV, Parquet through pyarrow (26 needs NumPy 2; LeRobot's own dataset package needs a
    # huggingface-hub that diffusers no longer runs with, so the format is written directly)
    "lerobot": [
        "av>=15,<16",
        "pyarrow>=15,<26",
    ],
    "dev": [
        "pytest>=8",
        "pytest-timeout>=2.3",
        "pytest-xdist>=3.5",
        "pyserial>=3.5",
    ],
}

setup(
    name="chicgrasp",
    version="0.1.0",
    description="Imitation learning for grasping chicken carcasses by both legs and rehanging them",
    packages=find_packages(include=["diffusion_policy", "diffusion_policy.*"]),
    python_requires=">=3.11,<3.12",
    install_requires=INSTALL_REQUIRES,
    extras_require=EXTRAS,
    # the top-level train.py / eval_sim.py / ... of a checkout call the same functions
    entry_points={"console_scripts": [
        "chicgrasp-train = diffusion_policy.scripts.train:cli",
        "chicgrasp-eval-sim = diffusion_policy.scripts.eval_sim:cli",
        "chicgrasp-eval-real = diffusion_policy.scripts.eval_real:main",
        "chicgrasp-demo-real = diffusion_policy.scripts.demo_real:main",
        "chicgrasp-generate-demos = diffusion_policy.scripts.generate_sim_demos:cli",
        "chicgrasp-checkpoint = diffusion_policy.common.checkpoint:main",
        "chicgrasp-dataset = diffusion_policy.scripts.dataset:cli",
    ]},
    # the Hydra configs and carcass exemplars travel inside the package (the top-level config/ of a
    # checkout links to diffusion_policy/config), so a wheel runs from any folder
    package_data={"diffusion_policy": ["config/*.yaml", "config/*/*.yaml", "config/*/*/*.yaml"]},
)
