"""Hostile input (issue 26): damaged files in a finished run, sizes and rates out of range, broken
plug-ins and imports, locks and stale results. Each gets one line naming the problem and the
fix (exit 2), never a traceback, and nothing already computed is lost."""

import json
import os
import shutil
import zipfile

import numpy as np
import pytest
import torch

from conftest import grid_data, one_line_error, write_config
from marlrefine.builders import env_from
from marlrefine.config import ConfigError, load_config, parse_config
from marlrefine.errors import EnvError
from marlrefine.experiment import architecture_for, new_networks
from marlrefine.pipeline import run_pipeline
from marlrefine.rl.rollout import ParamStarts, collect_episodes


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished one-pass grid run made by `marlrefine run`, and its config file."""
    root = tmp_path_factory.mktemp("hostile")
    config = write_config(root / "grid.toml", grid_data(certify={"enabled": False}))
    from marlrefine.cli import main
    assert main(["run", config, "--out", str(root / "run"), "--quiet"]) == 0
    return root / "run", config


def copy_of(finished, tmp_path):
    run, config = finished
    shutil.copytree(run, tmp_path / "run")
    return tmp_path / "run", config


DAMAGED = ["phases/type1.json", "phases/classify.json", "phases/loop.json", "inputs.json", "counterexamples.json",
           "metrics.json"]


@pytest.mark.parametrize("name", DAMAGED)
@pytest.mark.parametrize("content", ["{not json", '{"a": 1}', "[1, 2]", "\xff\xfe"])
def test_damaged_json_in_a_finished_run_is_one_line_for_run_refine_and_report(finished, tmp_path, capsys, name,
                                                                             content):
    run, config = copy_of(finished, tmp_path)
    (run / name).write_bytes(content.encode("latin-1"))
    for argv in (["run", config, "--out", str(run), "--quiet"], ["refine", "--run", str(run), "--quiet"],
                 ["report", str(run)]):
        from marlrefine.cli import main
        code = main(argv)
        err = capsys.readouterr().err.strip()
        if code == 0:  # recomputed what it could not read, never reported it
            assert (run / name).exists()
            continue
        assert code == 2 and err.startswith("marlrefine: error:") and "\n" not in err, (argv, err)
        assert "Traceback" not in err


@pytest.mark.parametrize("line", ['{"a": 1}', "42", '"text"', "[1]"])
def test_a_store_line_that_is_not_a_record_is_one_line_under_run(finished, tmp_path, capsys, line):
    run, config = copy_of(finished, tmp_path)
    store = run / "falsify" / "flame.jsonl"
    store.write_text(store.read_text() + line + "\n")
    one_line_error(capsys, ["run", config, "--out", str(run), "--quiet"], "flame.jsonl")


def test_non_utf8_toml_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'[env]\nid = "gridworld\xff"\n')
    one_line_error(capsys, ["run", str(bad), "--out", str(tmp_path / "run")], "UTF-8")


@pytest.mark.parametrize("section,key,value", [
    ("refine", "num_envs", 0), ("refine", "sub_iterations", -1), ("refine", "distance_episodes", 0),
    ("refine", "distance_episodes", -1), ("refine", "type2_check_every", 0), ("refine", "update_rounds", 0),
    ("refine", "type2_rounds", 0), ("refine", "type2_patience", -1), ("refine", "type2_epsilon", -1.0),
    ("refine", "anchor_episodes", -3),
    ("refine", "num_envs", 10_000_000), ("train", "num_envs", 10_000_000), ("falsify", "batch", 10_000_000),
    ("ppo", "epochs", -1), ("ppo", "minibatch_size", 0), ("ppo", "gamma", -0.5), ("ppo", "lam", -0.1),
    ("ppo", "lr", -1e-3), ("ppo", "clip", -0.2), ("ppo", "gamma", 1.5),
])
def test_sizes_and_rates_out_of_range_are_refused_at_load_time_naming_the_key(section, key, value):
    data = grid_data()
    if section == "ppo":
        data.setdefault("train", {}).setdefault("ppo", {})[key] = value
        where = f"train.ppo.{key}"
    else:
        data[section][key] = value
        where = f"{section}.{key}"
    with pytest.raises(ConfigError, match=where.replace(".", r"\.")) as e:
        parse_config(data, "test.toml")
    assert "\n" not in str(e.value)


def test_certify_samples_beyond_the_limit_is_one_line(capsys, tmp_path):
    one_line_error(capsys, ["certify", "--policy", "policies/gridworld", "--samples", "10000000000", "--out",
                            str(tmp_path / "c")], "certify.samples")


def test_a_factory_module_with_a_syntax_error_is_one_line(tmp_path, capsys, monkeypatch):
    (tmp_path / "broken_env.py").write_text("def make_env(num_envs:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    data = grid_data()
    data["env"]["factory"] = "broken_env:make_env"
    config = write_config(tmp_path / "f.toml", data)
    one_line_error(capsys, ["check-env", config], "broken_env")


def sb3_zip(path, data=None, policy=None, extra=None):
    with zipfile.ZipFile(path, "w") as z:
        if data is not None:
            z.writestr("data", data)
        if policy is not None:
            z.writestr("policy.pth", policy)
        for k, v in (extra or {}).items():
            z.writestr(k, v)
    return str(path)


def state_dict_bytes():
    import io

    import torch
    buf = io.BytesIO()
    torch.save({"log_std": torch.zeros(2)}, buf)
    return buf.getvalue()


@pytest.mark.parametrize("case,match", [("data not json", "not JSON"), ("data a list", "JSON list"),
                                        ("policy a pickle", "weights-only"), ("policy padded", "weights-only"),
                                        ("policy truncated", "weights-only"), ("data bytes", "not JSON")])
def test_a_malformed_sb3_zip_is_one_line(tmp_path, capsys, case, match):
    good_data, good_policy = '{"policy_kwargs": {}}', state_dict_bytes()
    data, policy = {"data not json": ("not json", good_policy), "data a list": ("[1, 2]", good_policy),
                    "policy a pickle": (good_data, b"cos\nsystem\n(S'touch pwned'\ntR."),  # would run a command
                    "policy padded": (good_data, b"\x00" * 64 + good_policy),
                    "policy truncated": (good_data, good_policy[:len(good_policy) // 2]),
                    "data bytes": (b"\xff\xfe", good_policy)}[case]
    model = sb3_zip(tmp_path / "m.zip", data, policy)
    one_line_error(capsys, ["import", "sb3", model, "--config", "configs/gridworld.toml", "--out",
                            str(tmp_path / "ckpt")], match)
    assert not (tmp_path / "ckpt").exists() and not os.path.exists("pwned")  # the pickle never ran


def test_lowering_max_rounds_on_a_finished_loop_drops_the_dropped_rounds_figures(tmp_path):
    data = grid_data(loop={"max_rounds": 2}, falsify={"budget": 24}, certify={"enabled": False},
                     refine={"retest": True})
    run = tmp_path / "run"
    two = run_pipeline(parse_config(data, "t.toml"), run, progress=False)
    assert len(two["loop"]["rounds"]) == 2
    data["loop"]["max_rounds"] = 1
    one = run_pipeline(parse_config(data, "t.toml"), run, progress=False)  # no --force: only the loop changed
    assert len(one["loop"]["rounds"]) == 1 and one["final"]["index"] == 1
    report = (run / "report.md").read_text()
    assert "rounds/1/retest" not in json.dumps(one) and "π_2" not in report


def test_refine_on_a_finished_unchanged_run_continues(finished, tmp_path, capsys):
    run, _ = copy_of(finished, tmp_path)
    before = (run / "metrics.json").read_text()
    from marlrefine.cli import main
    assert main(["refine", "--run", str(run), "--quiet"]) == 0, capsys.readouterr().err
    assert json.loads((run / "metrics.json").read_text())["first_pass"] == json.loads(before)["first_pass"]


def test_a_resume_with_another_loop_section_updates_the_policies_meta(finished, tmp_path):
    run, config = copy_of(finished, tmp_path)
    data = grid_data(certify={"enabled": False}, loop={"max_rounds": 1, "confirm_method": "random"})
    other = write_config(tmp_path / "other.toml", data)
    from marlrefine.cli import main
    assert main(["run", other, "--out", str(run), "--quiet", "--force"]) == 0
    for name in ("safe", "final"):
        meta = json.loads((run / "policies" / name / "meta.json").read_text())
        assert meta["config"]["loop"]["confirm_method"] == "random", name


def test_certify_into_a_run_directory_or_one_in_use_is_refused(finished, tmp_path, capsys):
    from marlrefine.rundir import DirectoryLock
    run, _ = copy_of(finished, tmp_path)
    config_before = (run / "config.toml").read_text()
    certify = ["certify", "--policy", "policies/gridworld", "--samples", "10", "--quiet", "--out"]
    with DirectoryLock(run):  # `run` is writing it
        one_line_error(capsys, certify + [str(run)], "is a run directory")
    one_line_error(capsys, certify + [str(run)], "is a run directory")
    assert (run / "config.toml").read_text() == config_before
    with DirectoryLock(tmp_path / "cert"):  # another certify is writing it
        one_line_error(capsys, certify + [str(tmp_path / "cert")], "in use")
    assert not (tmp_path / "cert" / "config.toml").exists()


def test_a_full_disk_during_a_checkpoint_save_is_one_line_and_leaves_no_partial_file(tmp_path, capsys, monkeypatch):
    import marlrefine.rl.checkpoint as checkpoint

    def full_disk(obj, path):  # what torch.save raises when the disk fills mid-write
        with open(path, "wb") as fh:
            fh.write(b"PK\x03\x04partial")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 704 vs 598")

    monkeypatch.setattr(checkpoint.torch, "save", full_disk)
    one_line_error(capsys, ["train", "configs/gridworld.toml", "--out", str(tmp_path / "pol"), "--iterations", "1",
                            "--quiet"], "the disk may be full")
    assert not list((tmp_path / "pol").glob("*.tmp"))


class _NaNAfterThreeSteps:
    """Wraps an env: copy 1's observation turns NaN at its third step (a start the env cannot
    simulate, as two MPE2 agents on one point are)."""

    def __init__(self, env):
        self._env, self._t = env, 0

    def __getattr__(self, name):
        return getattr(self._env, name)

    def reset(self, *args, **kwargs):
        self._t = 0
        return self._env.reset(*args, **kwargs)

    def step(self, actions):
        obs, reward, done, info = self._env.step(actions)
        self._t += 1
        if self._t == 3:
            obs = obs.copy()
            obs[1, 0, 0] = float("nan")
        return obs, reward, done, info


@pytest.mark.parametrize("refill", [0, 40])
def test_a_non_finite_observation_is_one_env_error_naming_the_start(refill):
    """Lock-step and refilled collections stop at the NaN with the start's parameters and step,
    instead of a policy acting on it (or torch failing deep inside)."""
    cfg = load_config("configs/cacc.toml")
    env = env_from(cfg, 4)
    policy, _ = new_networks(architecture_for(env, cfg), 0)
    params = np.array([[1.0, 0.5, 0.0, 0.0], [2.5, 1.0, 0.25, -0.5], [0.0, 0.0, 0.0, 0.0], [4.0, 2.0, 0.5, 0.5]])
    start = ParamStarts(params, order="cycle")
    with pytest.raises(EnvError, match=r"cacc: non-finite observation .* at step 3 of the episode from "
                                       r"mid_offset=2\.5, rear_offset=1, mid_speed=0\.25, rear_speed=-0\.5"):
        collect_episodes(_NaNAfterThreeSteps(env), policy, start, np.random.default_rng(0), torch.Generator(),
                         refill_steps=refill)
