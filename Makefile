# Two-command setup: `make demo` and `make test` (README). Each creates .venv if missing, installs
# the system library libusb-1.0-0 (open3d and pyrealsense2 need it) and the pinned package, then runs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: setup demo test test-all system-deps browser-deps clean-venv

setup: system-deps $(STAMP)

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Reinstall when the pins change.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $(STAMP)

system-deps:
	@bash scripts/ensure_system_deps.sh

browser-deps:
	@bash scripts/ensure_system_deps.sh --browser

demo: setup
	$(BIN)/kneenav demo

# The browser test needs Debian's chromium: installed when root, else that test is skipped.
test: setup
	@bash scripts/ensure_system_deps.sh --browser || echo "kneenav setup: no chromium: the browser test will be skipped"
	$(BIN)/python -m pytest -q -m "not slow" $(PYTEST_ARGS)

test-all: setup
	@bash scripts/ensure_system_deps.sh --browser || echo "kneenav setup: no chromium: the browser test will be skipped"
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

clean-venv:
	rm -rf $(VENV)
