import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MUJOCO_GL", "egl")

import warnings  # noqa: E402

import pytest  # noqa: E402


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
