"""Import a Stable-Baselines3 PPO policy (trained through SuperSuit's parameter sharing on one of
our envs' PettingZoo exports): the same deterministic actions as SB3, and `run` completes on it."""

import json
import zipfile

import numpy as np
import pytest
import torch

from marlrefine.builders import env_from
from marlrefine.cli import main
from marlrefine.config import load_config
from marlrefine.envs import as_parallel_env
from marlrefine.rl.checkpoint import load_checkpoint

sb3 = pytest.importorskip("stable_baselines3")
ss = pytest.importorskip("supersuit")


def train_sb3(env_id: str, path, steps: int, activation=None):
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.utils import set_random_seed

    vec = ss.pettingzoo_env_to_vec_env_v1(ss.black_death_v3(as_parallel_env(env_id)))
    vec = ss.concat_vec_envs_v1(vec, 2, num_cpus=0, base_class="stable_baselines3")
    set_random_seed(0)
    kwargs = {"net_arch": [32, 32], **({"activation_fn": activation} if activation else {})}
    model = sb3.PPO("MlpPolicy", vec, n_steps=128, batch_size=128, n_epochs=2, verbose=0, device="cpu",
                    policy_kwargs=kwargs)
    model.set_logger(Logger(None, []))  # SB3's default logger makes a directory under /tmp per learn()
    model.learn(total_timesteps=steps)
    model.save(path)
    vec.close()
    return model


@pytest.mark.parametrize("env_id,activation", [("gridworld", None), ("cacc", torch.nn.ReLU)])
def test_imported_policy_acts_as_sb3_predicts(tmp_path, env_id, activation):
    model = train_sb3(env_id, tmp_path / "model.zip", 2048, activation)
    assert main(["import", "sb3", str(tmp_path / "model.zip"), "--config", f"configs/{env_id}.toml",
                 "--out", str(tmp_path / "ckpt")]) == 0
    policy, _, meta = load_checkpoint(tmp_path / "ckpt")
    assert meta["imported_from"]["format"] == "stable-baselines3"
    env = env_from(load_config(f"configs/{env_id}.toml"), 128)
    obs = env.reset(seed=np.arange(128))  # 128 x 2 (grid) or 128 x 3 (CACC) agent observations
    for _ in range(3):  # observations from later states too
        obs, *_ = env.step(policy.act(obs, deterministic=True)[0])
    flat = obs.reshape(-1, obs.shape[-1])[:256]
    want, _ = model.predict(flat, deterministic=True)
    got = policy.act(obs, deterministic=True)[0].reshape(len(obs) * obs.shape[1], -1)[:256]
    np.testing.assert_allclose(got.reshape(want.shape), want, atol=1e-5)
    assert len(flat) == 256


def test_run_completes_on_an_imported_policy_and_bad_models_get_one_line(tmp_path, capsys):
    train_sb3("gridworld", tmp_path / "model.zip", 1024)
    assert main(["import", "sb3", str(tmp_path / "model.zip"), "--config", "configs/gridworld.toml",
                 "--out", str(tmp_path / "ckpt")]) == 0
    import tomllib

    from marlrefine.config import dumps_toml
    data = tomllib.loads(open("configs/gridworld.toml").read())
    data["run"]["policy"] = str(tmp_path / "ckpt")
    data["falsify"].update(budget=16, batch=8)
    data["refine"].update(sub_iterations=3, update_rounds=1, type2_iterations=3, type2_rounds=1, guard_episodes=0,
                          distance_episodes=16, anchor_episodes=16, baseline_a_iterations=1, retest=False)
    data["loop"] = {"max_rounds": 1}
    data["certify"] = {"samples": 64}
    (tmp_path / "run.toml").write_text(dumps_toml(data))
    assert main(["run", str(tmp_path / "run.toml"), "--out", str(tmp_path / "run")]) == 0
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["policy"] == str(tmp_path / "ckpt") and "certificate" in metrics
    # an unsupported layout: a CNN extractor's weights in the state dict
    with zipfile.ZipFile(tmp_path / "model.zip") as z, zipfile.ZipFile(tmp_path / "cnn.zip", "w") as out:
        for name in z.namelist():
            if name != "policy.pth":
                out.writestr(name, z.read(name))
        state = torch.load(z.open("policy.pth"), weights_only=True)
        state["features_extractor.cnn.0.weight"] = torch.zeros(4, 1, 3, 3)
        import io
        buf = io.BytesIO()
        torch.save(state, buf)
        out.writestr("policy.pth", buf.getvalue())
    capsys.readouterr()
    assert main(["import", "sb3", str(tmp_path / "cnn.zip"), "--config", "configs/gridworld.toml",
                 "--out", str(tmp_path / "x")]) == 2
    assert "unsupported SB3 policy: 'features_extractor.cnn.0.weight'" in capsys.readouterr().err
    assert main(["import", "sb3", str(tmp_path / "cnn.zip"), "--config", "configs/cacc.toml",
                 "--out", str(tmp_path / "x")]) == 2
    (tmp_path / "junk.zip").write_text("not a zip")
    assert main(["import", "sb3", str(tmp_path / "junk.zip"), "--config", "configs/gridworld.toml",
                 "--out", str(tmp_path / "x")]) == 2
    assert "is not a zip file" in capsys.readouterr().err
