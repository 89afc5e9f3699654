# `make test` and `make demo` each create .venv when missing and install
# torch==2.13.0 first, then the package, both through constraints.txt.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export SDL_VIDEODRIVER := dummy
export MUJOCO_GL := egl

.PHONY: test test-slow demo demo-gridworld demo-ant demo-sweep paper-baselines paper-tables egl bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e ".[test,sisl,mujoco,ray,sb3,onnx,tb]"
	touch $(STAMP)

# lint and type check first (seconds), then the fast tests
test: $(STAMP)
	$(PY) -m ruff check src tests benchmarks examples
	$(PY) -m mypy
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

# The whole loop on the shipped CACC platoon policy: falsify -> rounds of Type-1 -> Type-2 ->
# classify -> D_v -> a fresh campaign, until clean -> replays -> certify -> runs/demo/cacc/report.md
demo: $(STAMP)
	$(VENV)/bin/marlrefine evaluate --policy policies/cacc --episodes 200
	$(VENV)/bin/marlrefine run configs/cacc.toml --out runs/demo/cacc

# The paper's comparison (Fig. 5) on CACC: the demo's run, then baselines A and B added to it
paper-baselines: demo
	$(VENV)/bin/marlrefine baselines runs/demo/cacc

# Table 1 and Fig. 5 over 3 seeds on CACC, CACC's three-spec π_old (configs/cacc_three.toml; its
# sweep 13 min 34 s as written, another sweep on the second core, at 82688dd, 2026-12-24) and the grid world (docs/paper-tables.md; 27 min 19 s
# from a fresh clone at ad9d7fd, 18 and 9 min, with other jobs on the second core, 2026-12-18;
# the CACC sweep alone 9 min 58 s at 648f2f5, 2026-12-24, a multiwalker run beside it)
paper-tables: $(STAMP)
	$(VENV)/bin/marlrefine sweep configs/cacc.toml --refine --baselines --seeds 3 --out runs/sweep_cacc_paper
	$(VENV)/bin/marlrefine sweep configs/cacc_three.toml --refine --baselines --seeds 3 --out runs/sweep_cacc_three_paper
	$(VENV)/bin/marlrefine sweep configs/gridworld.toml --refine --baselines --seeds 3 --out runs/sweep_gw_paper

demo-gridworld: $(STAMP)
	$(VENV)/bin/marlrefine train configs/gridworld.toml --out runs/demo/policy
	$(VENV)/bin/marlrefine evaluate --policy runs/demo/policy --exhaustive
	$(VENV)/bin/marlrefine run configs/gridworld.toml --out runs/demo/gridworld

# MuJoCo renders headless through EGL (MUJOCO_GL=egl) for the ant's GIF replays
egl:
	@ldconfig -p | grep -q 'libEGL.so.1' || (apt-get update -qq && apt-get install -y -qq libegl1 libegl-mesa0)

# The walled multi-agent Ant: the shipped policy, then the whole loop (60 min 8 s from a fresh
# clone at 08a124d, 2026-12-24; docs/cost.md)
demo-ant: $(STAMP) egl
	$(VENV)/bin/marlrefine evaluate --policy policies/ant --config configs/ant.toml --episodes 200
	$(VENV)/bin/marlrefine run configs/ant.toml --out runs/demo/ant

# A multi-seed falsification sweep on Ray (2 workers)
demo-sweep: $(STAMP)
	$(VENV)/bin/marlrefine sweep configs/cacc.toml --seeds 4 --methods bo,random --budget 40 --backend ray --workers 2 --out runs/demo/sweep

bench: $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e ".[bench]"
	$(PY) benchmarks/spec_eval.py
	$(PY) benchmarks/falsification.py
	$(PY) benchmarks/rollout.py
	$(PY) benchmarks/bo_posterior.py --campaign
	$(PY) benchmarks/cacc_env.py
	$(PY) benchmarks/ant_env.py
	$(PY) benchmarks/multiwalker_training.py
	$(PY) benchmarks/sharding.py --env ant --policy policies/ant
	$(PY) benchmarks/sweep.py

clean:
	rm -rf $(VENV) runs/demo
