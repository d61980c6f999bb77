# Set-up and everyday commands. Every target builds the virtual environment first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
MODEL_DIR ?= artifacts/tiny
CONFIG ?= tiny
WEIGHTS ?= weights/tiny.safetensors
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: venv test test-slow test-all serve export bench clean

venv: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

test: venv
	$(PY) -m pytest -q -m "not slow"

test-slow: venv
	$(PY) -m pytest -q -m slow

test-all: venv
	$(PY) -m pytest -q

# Export the shipped weights once (again only when the weights or the code change).
export: $(MODEL_DIR)/manifest.json

$(MODEL_DIR)/manifest.json: $(VENV)/.installed $(wildcard $(WEIGHTS)) $(wildcard model/*.py export/*.py)
	@if [ -f $(WEIGHTS) ]; then \
	  $(VENV)/bin/resworld export --config $(CONFIG) --checkpoint $(WEIGHTS) --out $(MODEL_DIR); \
	else \
	  echo "no $(WEIGHTS): exporting a seeded random-init $(CONFIG) model (GET /v1/model says trained: false)"; \
	  $(VENV)/bin/resworld export --config $(CONFIG) --random-init --seed 0 --out $(MODEL_DIR); \
	fi

serve: export
	$(VENV)/bin/resworld serve --model-dir $(MODEL_DIR) --host $(HOST) --port $(PORT)

bench: venv
	$(VENV)/bin/resworld bench --json docs/benchmarks.json

clean:
	rm -rf artifacts .pytest_cache
