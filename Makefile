# `make test` and `make demo` each create .venv when missing and install
# torch==2.13.0 first, then the package, both through constraints.txt.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export SDL_VIDEODRIVER := dummy
export MUJOCO_GL := egl

.PHONY: test test-slow demo demo-gridworld bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e ".[test,sisl,mujoco,ray]"
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

# The whole loop on the shipped CACC platoon policy: falsify -> Type-1 -> Type-2 -> baselines
# -> retest -> D_v -> replays -> runs/demo/cacc/report.md
demo: $(STAMP)
	$(VENV)/bin/marlrefine evaluate --policy policies/cacc --episodes 200
	$(VENV)/bin/marlrefine run configs/cacc.toml --out runs/demo/cacc

demo-gridworld: $(STAMP)
	$(VENV)/bin/marlrefine train configs/gridworld.toml --out runs/demo/policy
	$(VENV)/bin/marlrefine evaluate --policy runs/demo/policy --exhaustive
	$(VENV)/bin/marlrefine run configs/gridworld.toml --out runs/demo/gridworld

bench: $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e ".[bench]"
	$(PY) benchmarks/spec_eval.py
	$(PY) benchmarks/falsification.py
	$(PY) benchmarks/rollout.py
	$(PY) benchmarks/multiwalker_training.py

clean:
	rm -rf $(VENV) runs/demo
