# Two commands on a fresh machine: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test setup bench clean

$(STAMP): pyproject.toml setup.py readers/_cdecode.c
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, asked for by name: pip then takes the CPU build on disk (2.13.0+cpu).
	# Resolved only as a dependency of the project, it picks PyPI's 2.13.0, a CUDA build of GBs.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

# The main job on the bundled sample log with the shipped weights: writes out/demo.motion.mcap
# (the log plus motion channels) and out/demo.rrd (a rerun recording).
demo: $(STAMP)
	mkdir -p out
	$(BIN)/workbench annotate examples/demo.mcap -o out/demo.motion.mcap --rrd out/demo.rrd --force

test: $(STAMP)
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) build *.egg-info readers/*.so
