# Set-up and everyday commands. Every target creates the environment it needs.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
CAGE := $(VENV)/bin/cage
# The torch build to install; override for another platform or CUDA version.
TORCH_SPEC ?= torch==2.14.1 torchvision==0.29.1
PYTEST_ARGS ?=
DEMO_DIR ?= outputs/demo

.PHONY: install test demo lint clean bench ablations ui

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet $(TORCH_SPEC) -e '.[dev,sim,lerobot]'
	touch $@

test: install
	$(PY) -m pytest -q $(PYTEST_ARGS)

# The main job on the built-in simulated benchmark: 100 scripted Transport demonstrations, make demo's CPU
# preset of CAGE (a small keypoint CNN, the causal perceiver, the Attn-UNet) trained on them, its learning
# curve (closed-loop L0 success of the kept checkpoints), the evaluation at L0, L1 (background, object,
# camera) and L2, and which of its inputs the trained policy uses (held-out episodes). The simulator waits
# for the policy, so it predicts at every control step (the official 4 is a real robot's latency budget:
# a prediction must fit in 0.4 s); on the same policy that raised L0 drop from 0.53 / 0.47 to 0.67 / 0.73
# (seeds 0 / 1, docs/learning-on-cpu.md).
DEMO_EPISODES ?= 100
DEMO_EVAL = --task transport --inference_interval 1
DEMO_RUN = "$$(ls -td $(DEMO_DIR)/runs/*/*/ | head -1)"
demo: install
	$(CAGE) data generate --task transport --episodes $(DEMO_EPISODES) --workers 2 --image_size 128 \
		--out $(DEMO_DIR)/shards --overwrite true
	$(CAGE) fit --config experiments/transport.yaml --config experiments/presets/cpu.yaml \
		--config experiments/presets/cpu_cnn.yaml --data.shards $(DEMO_DIR)/shards \
		--trainer.default_root_dir $(DEMO_DIR)/runs
	$(CAGE) curve --run $(DEMO_RUN) $(DEMO_EVAL) --trials 6 --out $(DEMO_DIR)/curve --overwrite true
	$(CAGE) evaluate --ckpt $(DEMO_RUN)policy $(DEMO_EVAL) \
		--levels default --trials 15 --out $(DEMO_DIR)/evaluation --overwrite true
	$(CAGE) reliance --ckpt $(DEMO_RUN)policy --shards $(DEMO_DIR)/shards \
		--out $(DEMO_DIR)/evaluation/reliance.json --overwrite true

# Inference latency per prediction at full size, the official agent's way against ours (frame-token cache,
# keys and values once per prediction) at a prediction every 4 and every step, CAGE against DP; a denoiser
# call with cage's convolutions against nn.Conv1d's; then the training step of make demo's preset (batch
# 32) and of the paper's CAGE (batch 2 on CPU), and data loading (DemoDataModule against per-window
# decoding and raw JPEG decode). Tables and JSON go to benchmarks/results/ (about 18 minutes on 2 CPU
# cores, bf16 rows included where the CPU computes in bf16; on a GPU: benchmarks/gpu.sh).
bench: install
	$(PY) benchmarks/latency.py
	$(PY) benchmarks/denoiser.py
	$(PY) benchmarks/train_step.py --policy demo --batch 32 --steps 5
	$(PY) benchmarks/train_step.py --policy full --batch 2 --steps 2
	$(PY) benchmarks/data_loading.py

# The paper's ablation table (CAGE, - Attn-UNet, - Perceiver, - DINOv2, DP on Transport at L0 and the
# three L1 shifts): trains and evaluates every member as nested MLflow runs, then writes the table.
# Re-running resumes. PRESET=smoke runs the grid in minutes; PRESET=paper is the paper's size (GPU).
# MEMBERS='[transport/dp]' runs a share of them (the table lists the rest as not finished yet);
# SEEDS='[0, 1, 2]' trains each once per seed (the table: mean and standard deviation).
PRESET ?= cpu
MEMBERS ?=
SEEDS ?=
ablations: install
	$(CAGE) study run ablations --preset $(PRESET) $(if $(MEMBERS),--members '$(MEMBERS)') $(if $(SEEDS),--seeds '$(SEEDS)')

# MLflow's UI over the default store, on http://127.0.0.1:5000 (compare runs, charts, artifacts).
ui: install
	MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false $(VENV)/bin/mlflow ui --backend-store-uri sqlite:///mlflow.db --host 127.0.0.1 --port 5000

lint: install
	$(VENV)/bin/ruff check cage tests
	$(VENV)/bin/ruff format --check cage tests

clean:
	rm -rf $(VENV) outputs runs mlruns mlflow.db .pytest_cache
