# `make test` and `make demo` each create .venv when missing and install
# torch==2.13.0 first, then the package, both through constraints.txt.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export SDL_VIDEODRIVER := dummy
export MUJOCO_GL := egl

.PHONY: test test-slow demo bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e ".[test,sisl]"
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

demo: $(STAMP)
	$(VENV)/bin/marlrefine train configs/gridworld.toml --out runs/demo/policy
	$(VENV)/bin/marlrefine evaluate --policy runs/demo/policy --exhaustive
	$(VENV)/bin/marlrefine run configs/gridworld.toml --out runs/demo/gridworld

bench: $(STAMP)
	$(PY) benchmarks/spec_eval.py
	$(PY) benchmarks/falsification.py

clean:
	rm -rf $(VENV) runs/demo
