# avatar: set-up, demo and tests. `make demo` and `make test` are all a new user needs.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.setup-done
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup demo test test-slow benchmark vendor-three clean

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile scripts/setup_system.sh tools/gltf-validator/package-lock.json \
          tools/browser/package-lock.json
	bash scripts/setup_system.sh
	$(PYTHON) -m venv $(VENV)
	# torch first and alone: the pinned CPU build (a looser request pulls a CUDA build)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test,distributed]'
	# mediapipe 0.10.21 is the last release with bundled models; --no-deps keeps its GUI
	# OpenCV and jax out (two cv2 packages overwrite each other)
	$(BIN)/pip install -q --no-deps mediapipe==0.10.21
	# roma 1.6 over the 1.7+ that anny asks for: 1.7+ imports torch's compiler on import (over a
	# second of every build); 1.6 has every function anny 0.6.2 calls (tests/test_runtime.py)
	$(BIN)/pip install -q --no-deps roma==1.6
	# checks the environment, then makes the body model's one-time caches (about a minute)
	$(BIN)/python -m avatar.doctor --prepare
	npm ci --prefix tools/gltf-validator --no-audit --no-fund --loglevel=error
	# playwright-core drives Debian's Chromium in the viewer's browser test
	npm ci --prefix tools/browser --no-audit --no-fund --loglevel=error
	touch $(STAMP)

demo: setup
	$(BIN)/avatar build avatar/data/samples/ryota.png -o out --force

test: setup
	$(BIN)/python -m pytest

test-slow: setup
	$(BIN)/python -m pytest -m slow

benchmark: setup
	$(BIN)/python scripts/benchmark_build.py

# Rebuild avatar/viewer/assets/three-viewer.min.js from the pinned three.js (tools/three).
vendor-three: setup
	npm ci --prefix tools/three --no-audit --no-fund --loglevel=error
	$(BIN)/python scripts/vendor_three.py

clean:
	rm -rf $(VENV) out .pytest_cache
