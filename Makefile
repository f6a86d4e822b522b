# Two entry points, each self-contained on a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
DETECT ?= venv-detect

.PHONY: demo test test-main test-detect setup setup-detect clean

$(BIN)/activemocap: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

# The detector's own environment: mediapipe 0.10.21 pins numpy<2 and protobuf<5.
$(DETECT)/.ready: scripts/setup-detect-env.sh
	PYTHON=$(PYTHON) bash scripts/setup-detect-env.sh $(DETECT)
	touch $@

setup: $(BIN)/activemocap

setup-detect: $(DETECT)/.ready

demo: setup
	$(BIN)/activemocap demo

test-main: setup
	$(BIN)/python -m pytest -q

test-detect: setup-detect
	$(DETECT)/bin/python -m pytest -q -p no:cacheprovider tests/test_perception_mediapipe.py

test: test-main test-detect

clean:
	rm -rf $(VENV) $(DETECT) build *.egg-info
