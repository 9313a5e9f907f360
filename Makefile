# mvtrack: every target installs what it needs (Debian packages included).
#   make demo   - simulate/calibrate/fit/track the shipped sample
#   make test   - the whole test suite
#   make bench  - benchmarks (table on stdout and in bench/results.md)

SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PYTHON ?= python3
# Debian packages for off-screen rendering on CPU machines: Mesa's llvmpipe via
# EGL (libegl1 libgl1 libgl1-mesa-dri), OSMesa as fallback (libosmesa6), libGL
# for pyglet's import (libxrender1), ffmpeg for codecs in tests.
APT_PACKAGES := libegl1 libgl1 libgl1-mesa-dri libegl-mesa0 libosmesa6 libxrender1 libglib2.0-0
PYOPENGL := PyOpenGL==3.1.9
PYTEST_WORKERS ?= 2

.PHONY: install system-deps test demo bench clean

install: $(STAMP)

system-deps:
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing" >&2; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing >/dev/null; \
	fi

$(STAMP): pyproject.toml Makefile
	@$(MAKE) --no-print-directory system-deps
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	# second step: a PyOpenGL that works with OSMesa and EGL (see pyproject.toml)
	$(PY) -m pip install -q --no-deps '$(PYOPENGL)'
	@touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -n $(PYTEST_WORKERS) tests

demo: $(STAMP)
	bash scripts/demo.sh

bench: $(STAMP)
	$(PY) -m mvtrack.bench --out bench/results.md

drift: $(STAMP) ; $(PY) -m mvtrack.harness --out docs/drift.png --json docs/drift.json --curves /tmp/mvtrack-drift/curves.npz

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache demo_out
