import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MUJOCO_GL", "egl")

import json  # noqa: E402
import tomllib  # noqa: E402
import warnings  # noqa: E402

import pytest  # noqa: E402

from marlrefine.cli import main  # noqa: E402
from marlrefine.config import dumps_toml, parse_config  # noqa: E402


@pytest.fixture
def strict_api_test():
    """PettingZoo's ``parallel_api_test`` with its warnings (UserWarnings: not numpy, wrong dtype,
    missing spaces, ...) turned into failures; DeprecationWarnings stay warnings (Box2D)."""
    from pettingzoo.test import parallel_api_test

    def run(env, num_cycles: int) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("error", UserWarning)
            parallel_api_test(env, num_cycles=num_cycles)

    return run


# --------------------------------------------------------------------------- #
# helpers shared by test modules (`from conftest import ...`)                  #
# --------------------------------------------------------------------------- #
POLICY = "policies/gridworld"
BASE = tomllib.loads(open("configs/gridworld.toml").read())


def grid_data(**sections):
    """The grid-world config as a dict, with small budgets and ``sections`` merged in."""
    data = json.loads(json.dumps(BASE))
    data["run"]["policy"] = POLICY
    data["falsify"].update(budget=16, batch=8)
    data["refine"].update(num_envs=16, sub_iterations=3, update_rounds=1, update_rollouts=1, type2_iterations=4,
                          type2_rounds=1, type2_check_every=2, anchor_episodes=32, guard_episodes=32, baselines=False,
                          retest=False,
                          distance_episodes=16)
    data["run"]["replay_every"] = 0
    data["loop"] = {"max_rounds": 1}  # one pass (tests/test_loop.py runs rounds)
    for name, values in sections.items():
        if name == "specs":
            data["specs"] = values
        else:
            data.setdefault(name, {}).update(values)
    return data


def grid_config(**sections):
    return parse_config(grid_data(**sections), "test.toml")


def write_config(path, data):
    path.write_text(dumps_toml(data))
    return str(path)


def one_line_error(capsys, argv, match):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("marlrefine: error:") and "\n" not in err and "Traceback" not in err, err
    assert match in err, err
    return err


def without_seconds(x):
    if isinstance(x, dict):
        return {k: without_seconds(v) for k, v in x.items() if k not in ("seconds", "wall_seconds")}
    if isinstance(x, list):
        return [without_seconds(v) for v in x]
    return x
