# make train: set up .venv if needed and train stage 1 (the paper preset on a GPU, the cpu preset without one; it says which).
# make test:  set up .venv if needed and run the default test suite (< 10 min on 2 cores).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
ARGS ?=

.PHONY: train test test-slow bench clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU build of torch: on a machine that has it on disk pip takes it from there;
	# elsewhere pip's normal torch satisfies the project's torch>=2.4.
	$(PY) -m pip install -q torch==2.13.0 || $(PY) -m pip install -q "torch>=2.4"
	# gpu: MuJoCo Warp, for a GPU and for the CPU-vs-Warp parity tests (Warp runs on the CPU too)
	$(PY) -m pip install -q -e ".[dev,gpu]"
	# mujica play renders offscreen through the system's EGL (or OSMesa): install it where apt can
	ldconfig -p | grep -q -e libEGL.so.1 -e libOSMesa.so || (command -v apt-get >/dev/null && apt-get install -y -q libegl1 libosmesa6) \
		|| echo "note: no EGL or OSMesa library: mujica play cannot render here"
	touch $@

train: $(VENV)/.installed
	$(VENV)/bin/mujica train $(ARGS)

test: $(VENV)/.installed
	$(PY) -m pytest -q $(ARGS)

test-slow: $(VENV)/.installed
	$(PY) -m pytest -q -m slow $(ARGS)

bench: $(VENV)/.installed
	$(VENV)/bin/mujica bench env
	$(VENV)/bin/mujica bench learn --minutes 30

clean:
	rm -rf $(VENV) *.egg-info
