"""ONNX export: onnxruntime gives the torch policy's deterministic actions (to 1e-5)."""

import numpy as np
import pytest

from marlrefine.builders import env_from
from marlrefine.cli import main
from marlrefine.config import load_config
from marlrefine.rl.checkpoint import load_checkpoint

ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")


@pytest.mark.parametrize("name", ["cacc", "gridworld"])  # a Box (tanh-squashed) and a Discrete policy
def test_onnx_matches_torch(tmp_path, name):
    assert main(["export", "--policy", f"policies/{name}", "--format", "onnx", "--out", str(tmp_path / "p.onnx")]) == 0
    policy, _, _ = load_checkpoint(f"policies/{name}")
    env = env_from(load_config(f"configs/{name}.toml"), 64)
    obs = env.reset(seed=np.arange(64))
    session = ort.InferenceSession(str(tmp_path / "p.onnx"))
    for _ in range(5):
        want = policy.act(obs, deterministic=True)[0]
        got = session.run(None, {"obs": obs.astype(np.float32)})[0]
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, atol=1e-5)
        obs, *_ = env.step(want)


def test_onnx_export_bad_paths_get_one_line(tmp_path, capsys):
    assert main(["export", "--policy", "policies/gridworld", "--out", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err
    assert main(["export", "--policy", str(tmp_path / "none"), "--out", str(tmp_path / "p.onnx")]) == 2
    assert "no checkpoint directory" in capsys.readouterr().err
