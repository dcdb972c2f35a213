# ChicGrasp: `make install` builds .venv from the repo's own files; `make test` runs the suite.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: install test test-all bench system-deps clean-venv

system-deps:
	bash scripts/install_system_deps.sh

$(VENV)/.installed: setup.py
	bash scripts/install_system_deps.sh
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip wheel setuptools
	$(BIN)/python -m pip install -q -e '.[dev,real]'
	touch $@

install: $(VENV)/.installed

# Default suite: everything not marked slow (well under 20 minutes on 2 CPU cores).
test: install
	WANDB_MODE=disabled $(BIN)/python -m pytest -q -m "not slow" tests

# Everything, slow end-to-end runs included.
test-all: install
	WANDB_MODE=disabled $(BIN)/python -m pytest -q tests

bench: install
	$(BIN)/python benchmarks/bench_replay_buffer.py

clean-venv:
	rm -rf $(VENV)

# ---- quickstart: simulated demos -> low-dim diffusion policy trained on the CPU -> Table I ------
# CPU-sized on purpose: the low-dim diffusion policy (joints, TCP, jaws and the sim's oracle leg
# points; U-Net [32, 64, 128]) trains in minutes on 2 cores, where the image policy (three
# ResNet-18 trunks) needs hours. It is the same workspace, config and policy class as the
# full-size runs; only sizes differ. Full size on a GPU (the paper's setting, three cameras):
#   python -m diffusion_policy.scripts.generate_sim_demos --n 50 -o data/demos/chicken_sim.zarr
#   python train.py --config-name=train_diffusion_unet_image task.dataset_path=data/demos/chicken_sim.zarr
#   python eval_sim.py --checkpoint data/outputs/<date>/<time>_train_diffusion_unet_image_chicken_sim_image/checkpoints/latest.ckpt --n 50
QS_DEMOS ?= 50
QS_STORE ?= data/demos/quickstart_lowdim.zarr
QS_RUN ?= data/outputs/quickstart/train_diffusion_unet_lowdim
QS_EVAL_N ?= 50
QS_TRAIN_ARGS ?= training.num_epochs=300 dataloader.batch_size=64 'policy.down_dims=[32,64,128]' \
	optimizer.lr=1e-3 training.lr_warmup_steps=200 training.val_every=50 training.checkpoint_every=50 \
	training.rollout_every=0 dataloader.num_workers=0 val_dataloader.num_workers=0

.PHONY: quickstart
quickstart: install
	@n=$$($(BIN)/python -c "import sys; from diffusion_policy.common.replay_buffer import ReplayBuffer as R; \
	p='$(QS_STORE)'; import os; print(max(0, $(QS_DEMOS) - (R.create_from_path(p, mode='r').n_episodes if os.path.exists(p) else 0)))"); \
	if [ $$n -gt 0 ]; then $(BIN)/python -m diffusion_policy.scripts.generate_sim_demos --n $$n \
	--cameras none -o $(QS_STORE); else echo "$(QS_STORE) already holds $(QS_DEMOS) demos"; fi
	$(BIN)/python train.py --config-name=train_diffusion_unet_lowdim task.dataset_path=$(QS_STORE) \
	hydra.run.dir=$(QS_RUN) training.resume=true $(QS_TRAIN_ARGS)
	$(BIN)/python eval_sim.py --checkpoint $(QS_RUN)/checkpoints/latest.ckpt --n $(QS_EVAL_N) \
	--name diffusion_unet_lowdim_cpu -o $(QS_RUN)/eval
