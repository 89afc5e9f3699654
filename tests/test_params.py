import numpy as np
import pytest

from marlrefine.envs import EnvError, ParamSpace


def test_bounds_checked_with_one_line_message():
    with pytest.raises(EnvError, match="bounds of 'b' have low 3.0 > high 1.0; swap them"):
        ParamSpace(["a", "b"], [0, 3], [1, 1])
    with pytest.raises(EnvError, match="2 names but 1 low"):
        ParamSpace(["a", "b"], [0], [1, 1])


def test_sample_valid_clip_unit_roundtrip():
    space = ParamSpace(["x", "k"], [-1, 0], [1, 4], integer=[False, True], constraint=lambda p: p[:, 1] != 2)
    rng = np.random.default_rng(0)
    p = space.sample(500, rng)
    assert space.valid(p).all() and set(np.unique(p[:, 1])) == {0, 1, 3, 4}
    assert np.array_equal(space.clip([[5.0, 3.4]]), [[1.0, 3.0]])
    assert np.allclose(space.from_unit(space.to_unit(p)), p)
    assert space.valid(np.array([[0.0, 1.5], [2.0, 1.0], [0.0, 2.0]])).tolist() == [False, False, False]
    with pytest.raises(EnvError, match=r"shape \(n, 2\)"):
        space.valid(np.zeros((3, 3)))
    assert np.array_equal(space.sample(5, np.random.default_rng(7)), space.sample(5, np.random.default_rng(7)))
