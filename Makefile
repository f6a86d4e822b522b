# Two entry points, each self-contained on a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
DETECT ?= venv-detect

.PHONY: demo demo-detector test test-main test-detect setup setup-detect clean

# pip says what it downloads and installs (no --quiet: a fresh set-up takes minutes and must not look hung).
PIP_INSTALL := $(BIN)/pip install --progress-bar off --disable-pip-version-check

$(BIN)/activemocap: pyproject.toml
	@echo "== setting up $(VENV): pip, torch 2.13.0, then activemocap, its test dependencies and the [cluster] extra (a few minutes on a fresh clone)"
	$(PYTHON) -m venv $(VENV)
	$(PIP_INSTALL) --upgrade pip
	$(PIP_INSTALL) torch==2.13.0
	$(PIP_INSTALL) -e '.[test,cluster]'
	touch $@
	@echo "== $(VENV) is ready: run the commands of README.md as $(BIN)/activemocap, or after 'source $(BIN)/activate'"

# The detector's own environment: mediapipe 0.10.21 pins numpy<2 and protobuf<5.
$(DETECT)/.ready: scripts/setup-detect-env.sh
	PYTHON=$(PYTHON) bash scripts/setup-detect-env.sh $(DETECT)
	touch $@

setup: $(BIN)/activemocap

setup-detect: $(DETECT)/.ready

demo: setup
	$(BIN)/activemocap demo

# The same flight with the real detector: the bridge renders the human, MediaPipe makes the observations.
demo-detector: setup setup-detect
	ACTIVEMOCAP_DETECT_PYTHON=$(abspath $(DETECT))/bin/python $(BIN)/activemocap demo --observations detector --record

# The detector's environment first: the main suite's detector-in-the-loop tests run the node from it.
test-main: setup setup-detect
	ACTIVEMOCAP_DETECT_PYTHON=$(abspath $(DETECT))/bin/python $(BIN)/python -m pytest -q

test-detect: setup-detect
	$(DETECT)/bin/python -m pytest -q -p no:cacheprovider tests/test_perception_mediapipe.py

test: test-main test-detect

clean:
	rm -rf $(VENV) $(DETECT) build *.egg-info
