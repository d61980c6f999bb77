# Set-up and everyday commands. Each target builds the virtual environment it needs first:
# serving needs only the runtime (no torch, no dev tools), testing and training everything.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# The shipped model, exported to ONNX beside its weights (make ship-export writes it; a test
# checks it against a fresh export): serving it needs no torch and no export step.
SHIPPED_MODEL := weights/tiny-export
MODEL_DIR ?= $(SHIPPED_MODEL)
# make export: WEIGHTS (a safetensors checkpoint) exported to EXPORT_DIR; serve it with MODEL_DIR=$(EXPORT_DIR).
CONFIG ?= tiny
WEIGHTS ?= weights/tiny.safetensors
EXPORT_DIR ?= artifacts/tiny
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: venv serve-venv test test-all serve export ship-export bench clean

# The runtime only: onnxruntime, FastAPI and the clients (pyproject's serve extra).
serve-venv: $(VENV)/.serve-installed

$(VENV)/.serve-installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -e '.[serve]'
	touch $@

# Everything: torch (pinned), the export and training side, the test tools.
venv: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml $(VENV)/.serve-installed
	$(PY) -m pip install -q --disable-pip-version-check torch==2.13.0
	$(PY) -m pip install -q --disable-pip-version-check -e '.[dev]'
	touch $@

# Two pytest-xdist workers, a test file each at a time: much of the suite waits on real
# servers (replicas, nginx, redis, chromium) rather than on the CPU.
TEST_WORKERS ?= 2
test: venv system-deps
	$(VENV)/bin/lint-imports
	$(PY) -m pytest -q -m "not slow" -n $(TEST_WORKERS) --dist loadfile

test-all: venv system-deps
	$(VENV)/bin/lint-imports
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

# Export WEIGHTS to EXPORT_DIR (again only when the weights or the code change).
export: $(EXPORT_DIR)/manifest.json

$(EXPORT_DIR)/manifest.json: $(VENV)/.installed $(WEIGHTS) $(wildcard model/*.py export/*.py resworld/*.py resworld_runtime/*.py)
	$(VENV)/bin/resworld export --config $(CONFIG) --checkpoint $(WEIGHTS) --out $(EXPORT_DIR)

# Re-export the shipped weights into the shipped model (after retraining them or changing the graphs).
ship-export: venv
	rm -rf $(SHIPPED_MODEL)
	$(VENV)/bin/resworld export --config tiny --checkpoint weights/tiny.safetensors --out $(SHIPPED_MODEL)

serve: serve-venv
	$(VENV)/bin/resworld serve --model-dir $(MODEL_DIR) --host $(HOST) --port $(PORT)

# Store (redis-server), $(REPLICAS) replicas and the nginx session router on $(HOST):$(PORT) (docs/deploy.md).
REPLICAS ?= 2
.PHONY: fleet system-deps
fleet: serve-venv system-deps
	$(VENV)/bin/resworld fleet --model-dir $(MODEL_DIR) --replicas $(REPLICAS) --host $(HOST) --port $(PORT) --state-file artifacts/fleet.json

# nginx and redis-server (Debian packages) run the fleet and its tests, chromium the viewer tests; installed only when missing.
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
system-deps:
	@if ! { command -v nginx || test -x /usr/sbin/nginx; } >/dev/null 2>&1 || ! command -v redis-server >/dev/null 2>&1; then \
	  echo "installing nginx and redis-server: apt-get update && apt-get install -y nginx redis-server"; \
	  $(SUDO) apt-get update && $(SUDO) env DEBIAN_FRONTEND=noninteractive apt-get install -y nginx redis-server; \
	fi
	@if [ ! -x /usr/bin/chromium ]; then \
	  echo "installing chromium (the viewer's browser tests): apt-get update && apt-get install -y chromium"; \
	  $(SUDO) apt-get update && $(SUDO) env DEBIAN_FRONTEND=noninteractive apt-get install -y chromium; \
	fi

# The service on the shipped model, synthetic scenes streamed to it live, the viewer URL printed (Ctrl-C stops).
.PHONY: demo
demo: serve-venv
	$(VENV)/bin/resworld demo --model-dir $(MODEL_DIR) --port $(PORT)

bench: venv
	$(VENV)/bin/resworld bench --write-docs

# The store write-through, failover and 1-vs-2-replica measurements: docs/FLEET.md + docs/fleet.json.
.PHONY: bench-fleet
bench-fleet: venv system-deps
	$(VENV)/bin/resworld bench fleet --model-dir $(MODEL_DIR)

# Soak (closed loop, SOAK_SESSIONS for SOAK_S) then open-loop overload (OVERLOAD x capacity
# for OVERLOAD_S) on a server it starts itself: docs/SOAK.md + docs/soak.json.
# A quick check: make soak SOAK_S=20 OVERLOAD_S=10 SOAK_MD=/tmp/soak.md SOAK_JSON=/tmp/soak.json
SOAK_SESSIONS ?= 16
SOAK_S ?= 600
OVERLOAD ?= 4
OVERLOAD_S ?= 60
SOAK_MD ?= docs/SOAK.md
SOAK_JSON ?= docs/soak.json
.PHONY: soak
soak: venv
	$(VENV)/bin/resworld bench soak --model-dir $(MODEL_DIR) --sessions $(SOAK_SESSIONS) --soak-s $(SOAK_S) \
	  --overload $(OVERLOAD) --overload-s $(OVERLOAD_S) --markdown $(SOAK_MD) --json $(SOAK_JSON)

clean:
	rm -rf artifacts .pytest_cache

# Closed-loop driving of the shipped model and its baselines (docs/driving.md): DRIVE_SCENES episodes of the held-out DRIVE_SEED.
DRIVE_SCENES ?= 8
DRIVE_SEED ?= 1
.PHONY: drive
drive: venv
	$(VENV)/bin/resworld drive --model-dir $(MODEL_DIR) --scenes $(DRIVE_SCENES) --seed $(DRIVE_SEED) --workers 2 --pdm-every 4 \
	  --json artifacts/drive/drive.json --markdown artifacts/drive/drive.md --out artifacts/drive

# Every failure the fleet heals, scripted on a real fleet (3 replicas, 6 sessions streaming, every plan
# checked against one undisturbed server): the Chaos section of docs/FLEET.md + docs/chaos.json.
.PHONY: chaos
chaos: serve-venv system-deps
	$(VENV)/bin/resworld bench chaos --model-dir $(MODEL_DIR)

# The whole ablation (5 variants x 2 seeds) on one GPU, the 10 runs at once (docs/training.md, "Ablation").
# Needs no network: python3 with a CUDA build of torch (a .venv here is used when it exists), and the
# dataset, generated first on the same machine when missing (resworld synth, about 200 s on one core).
# Sized to end within about 10 minutes on one H100: an estimate until run (ABL_STEPS etc. resize it).
# Checkpoints go to ABL_OUT; the small files to keep (a JSON per run, the table) to ABL_RESULTS.
ABL_PYTHON ?= $(if $(wildcard $(PY)),$(PY),$(PYTHON))
ABL_DATA ?= data/synth-tiny-train
ABL_NAME ?= gpu-600
ABL_OUT ?= runs/ablation-$(ABL_NAME)
ABL_RESULTS ?= docs/ablation/$(ABL_NAME)
ABL_DEVICE ?= cuda
ABL_JOBS ?= 10
ABL_STEPS ?= 600
ABL_BATCH ?= 8
ABL_WARMUP ?= 100
ABL_EMA_RAMP ?= 200
ABL_EVAL_EVERY ?= 200
ABL_EVAL_SAMPLES ?= 128
.PHONY: ablation-gpu ablation-gpu-device
ablation-gpu: ablation-gpu-device $(ABL_DATA)/index.json
	PYTHONUNBUFFERED=1 $(ABL_PYTHON) -m resworld_cli ablation --data $(ABL_DATA) --out $(ABL_OUT) --results $(ABL_RESULTS) \
	  --device $(ABL_DEVICE) --jobs $(ABL_JOBS) --variants baseline,tr-world,fgtr,full,full+future --seeds 0,1 \
	  --steps $(ABL_STEPS) --batch-size $(ABL_BATCH) --warmup-steps $(ABL_WARMUP) --ema-ramp $(ABL_EMA_RAMP) \
	  --eval-every $(ABL_EVAL_EVERY) --eval-samples $(ABL_EVAL_SAMPLES)

$(ABL_DATA)/index.json:
	$(ABL_PYTHON) -m resworld_cli synth --scenes 80 --seed 0 --out $(ABL_DATA) --quiet

# Refuses at once, before the data is generated, when the device is not there.
ablation-gpu-device:
	@$(ABL_PYTHON) -c 'import sys, model.train as t; t.resolve_device(sys.argv[1])' $(ABL_DEVICE) 2>/dev/null || \
	  { echo "ablation-gpu: device $(ABL_DEVICE) is not available to $(ABL_PYTHON) (no GPU, or no CUDA build of torch)" >&2; exit 2; }

# The drive loop's latency against nuPlan's 1 s budget: tiny at 1, 4 and 16 episodes at once, official fp32 and int8
# on this CPU, on servers it starts (about 5 minutes on a quiet 2-core machine; the official export and its int8
# copy are made once, in artifacts/bench): the "drive-loop" section of docs/BENCHMARKS.md + docs/drive-loop.json.
.PHONY: bench-drive
bench-drive: venv
	$(VENV)/bin/resworld bench drive-loop --model-dir $(MODEL_DIR) --write-docs

# onnxruntime's CUDA and TensorRT providers (IO binding, history on the device) against PyTorch eager and
# torch.compile on one NVIDIA GPU, tiny and official: docs/BENCHMARKS-GPU.md + docs/benchmarks-gpu.json.
# Runs in a virtual environment of its own, GPU_VENV: torch==2.13.0 from the package registry (the CUDA build on
# Linux), onnxruntime-gpu in place of onnxruntime, TensorRT's wheel; the host's .venv (CPU torch) is left alone.
# Sized to end within about 8 minutes on one H100 with the venv to make (docs/BENCHMARKS-GPU.md has the estimate
# and how it is made up); measurements not started after GPU_BUDGET_S are skipped and marked so.
# A check of the code on any machine: $(VENV)/bin/resworld bench gpu --dry-run --configs tiny --json /tmp/gpu.json
GPU_VENV ?= .venv-gpu
GPU_PY := $(GPU_VENV)/bin/python
GPU_TORCH ?= torch==2.13.0
GPU_ORT ?= onnxruntime-gpu
GPU_TENSORRT ?= tensorrt-cu13
GPU_BUDGET_S ?= 330
.PHONY: bench-gpu bench-gpu-venv bench-gpu-device
bench-gpu: bench-gpu-device bench-gpu-venv
	PYTHONUNBUFFERED=1 $(GPU_VENV)/bin/resworld bench gpu --budget-s $(GPU_BUDGET_S) --write-docs

bench-gpu-venv: $(GPU_VENV)/.installed

# onnxruntime (a dependency of the serve extra) and onnxruntime-gpu ship the same module: the GPU one goes in last.
$(GPU_VENV)/.installed: pyproject.toml
	test -x $(GPU_PY) || $(PYTHON) -m venv $(GPU_VENV)
	$(GPU_PY) -m pip install -q --disable-pip-version-check $(GPU_TORCH)
	$(GPU_PY) -m pip install -q --disable-pip-version-check -e '.[dev]'
	$(GPU_PY) -m pip uninstall -q -y onnxruntime
	$(GPU_PY) -m pip install -q --disable-pip-version-check $(GPU_ORT) $(GPU_TENSORRT)
	@$(GPU_PY) -c 'import sys, torch; sys.exit(0 if torch.version.cuda else 1)' || \
	  { echo "bench-gpu: $(GPU_TORCH) installed without CUDA (a CPU build); give GPU_TORCH a CUDA build" >&2; exit 2; }
	touch $@

# Refuses at once, before anything is installed, when there is no NVIDIA GPU.
bench-gpu-device:
	@command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1 || \
	  { echo "bench-gpu: no NVIDIA GPU here (nvidia-smi is missing or lists no device)" >&2; exit 2; }
