"""Config validation and the command line: one-line errors, train -> evaluate."""

import json
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from marlrefine.cli import main
from marlrefine.config import ConfigError, dumps_toml, load_config, parse_config

BASE = tomllib.loads(open("configs/gridworld.toml").read())


def with_(**changes):
    data = json.loads(json.dumps(BASE))
    for path, value in changes.items():
        node = data
        keys = path.split("__")
        for k in keys[:-1]:
            node = node[int(k)] if k.isdigit() else node[k]
        node[keys[-1]] = value
    return data


@pytest.mark.parametrize("data, match", [
    (with_(train__epochs=3), r"unknown key 'train.epochs'; valid keys in \[train\]: seed"),
    (with_(train__ppo__lr="fast"), "'train.ppo.lr' must be float"),
    (with_(train__num_envs=0), "num_envs"),
    (with_(policy__critic="psychic"), "policy.critic"),
    (with_(specs__0__formula="always(heat[i] > 0)"), "unknown signal 'heat'.*known signals: col, dist, reward, row"),
    (with_(specs__0__formula="always(reward[i] > )"), "malformed formula at column"),
    (with_(specs__1__name="flame"), "duplicate spec names"),
    (with_(env__layout=["..Q"]), "unknown cell character 'Q'"),
    (with_(env__colour="red"), "bad options"),
    ({"train": {}}, r"missing \[env\] id"),
    ({**BASE, "extra": {}}, r"unknown section \[extra\]"),
    (with_(train__start_box={"heat": [0, 1]}), r"\[train\] start_box: 'heat' is not a parameter; use one of row0, col0"),
    (with_(train__start_box={"row0": [3, 1]}), r"train.start_box.row0 has low 3 > high 1; swap them"),
    (with_(train__start_box={"row0": [0, 99]}), r"'row0' = \[0, 99\] must lie inside the box's \[0, 5\] with low <= high"),
    (with_(train__start_box={"row0": 2}), r"start_box.row0 must be \[low, high\]"),
    (with_(train__start_box=2), r"start_box must be a table"),
])
def test_config_errors_name_the_key_and_the_fix(data, match):
    with pytest.raises(ValueError, match=match) as e:
        parse_config(data)
    assert "\n" not in str(e.value)


def test_resolved_config_roundtrips_through_toml(tmp_path):
    cfg = load_config("configs/gridworld.toml")
    path = tmp_path / "c.toml"
    path.write_text(cfg.to_toml())
    again = load_config(path)
    assert again.to_dict() == cfg.to_dict()
    assert tomllib.loads(dumps_toml({"a": {"b": [1, 2.5, "x\"y"], "c": True}}))["a"]["b"][2] == 'x"y'


def test_start_box_draws_training_starts_inside_it_and_leaves_the_other_parameters_whole(tmp_path):
    """[train] start_box: the starts a training draws lie in the named ranges, the other
    parameters over the env's whole box; the resolved config keeps it, and without it a run's
    training inputs are as before the option."""
    from marlrefine.phases import PHASES
    from marlrefine.rl.rollout import NominalStarts
    from marlrefine.run_store import phase_inputs

    data = tomllib.loads(open("configs/cacc.toml").read())
    data["train"]["start_box"] = {"mid_offset": [0.0, 0.5], "mid_speed": [-0.1, 0.1]}
    data["run"] = {}  # the run trains π_old, so [train] is among its inputs
    cfg = parse_config(data, "t.toml")
    full = cfg.probe_env.param_space
    space = full.narrowed(cfg.train.start_box)
    params, seeds = NominalStarts(space).draw(cfg.probe_env, np.random.default_rng(0), 2000)
    assert params[:, 0].min() >= 0 and params[:, 0].max() <= 0.5
    assert params[:, 2].min() >= -0.1 and params[:, 2].max() <= 0.1
    assert params[:, 1].max() > 2.9 and params[:, 3].min() < -0.99  # rear_offset, rear_speed: the whole range
    path = tmp_path / "c.toml"
    path.write_text(cfg.to_toml())
    assert load_config(path).train.start_box == cfg.train.start_box
    del data["train"]["start_box"]
    plain = parse_config(data, "t.toml")
    assert "start_box" not in plain.to_dict()["train"]
    assert phase_inputs(plain, PHASES)["falsify"] != phase_inputs(cfg, PHASES)["falsify"]  # π_old is trained differently
    data["train"]["start_box"] = {}
    assert phase_inputs(parse_config(data, "t.toml"), PHASES) == phase_inputs(plain, PHASES)


def test_missing_config_file():
    with pytest.raises(ConfigError, match="not found"):
        load_config("nope.toml")


def test_cli_errors_are_one_line_exit_2(capsys, tmp_path):
    assert main(["evaluate", "--policy", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("marlrefine: error: no checkpoint directory") and "\n" not in err
    bad = tmp_path / "bad.toml"
    bad.write_text("[env\nid=1")
    assert main(["train", str(bad)]) == 2
    assert "invalid TOML" in capsys.readouterr().err


def test_cli_train_then_evaluate(tmp_path, capsys):
    out = tmp_path / "pol"
    assert main(["train", "configs/gridworld.toml", "--out", str(out), "--iterations", "2", "--quiet"]) == 0
    assert (out / "meta.json").exists() and (out / "learning_curve.png").exists() and (out / "config.toml").exists()
    report = tmp_path / "ev.json"
    assert main(["evaluate", "--policy", str(out), "--exhaustive", "--json", str(report)]) == 0
    res = json.loads(report.read_text())
    assert res["episodes"] == 625 and set(res["violation_rate"]) == {"flame", "collision"}
    assert res["exact_classes"]["type1"] > 0 and 0 <= res["goal_rate_given_reachable"] <= 1


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "marlrefine.cli", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and "marlrefine" in r.stdout


def test_bad_thread_count_is_a_one_line_error(monkeypatch, capsys):
    monkeypatch.setenv("MARLREFINE_THREADS", "two")
    assert main(["evaluate", "--policy", "policies/gridworld", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "MARLREFINE_THREADS must be a positive integer" in err


def test_top_level_help_prints(capsys):
    """`marlrefine --help` formats every subcommand's help (a bare '%' in one used to crash it)."""
    from marlrefine.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "certify" in capsys.readouterr().out
