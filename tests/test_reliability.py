"""Hostile input: stale run directories, names that would escape --out, two writers at once,
stores without identity or with damage, and bad input that must end in one line (exit 2)."""

import dataclasses
import json
import logging
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from conftest import BASE, POLICY, grid_config, grid_data, one_line_error, without_seconds, write_config
from marlrefine.builders import env_from
from marlrefine.cli import build_parser, main
from marlrefine.config import ConfigError, parse_config
from marlrefine.experiment import architecture_for, load_policy, new_networks
from marlrefine.falsification import falsify_policy
from marlrefine.falsify.store import EvaluationStore, StoreError
from marlrefine.pipeline import run_pipeline
from marlrefine.rl.checkpoint import save_checkpoint
from marlrefine.rundir import DirectoryLock, RunDirError
from marlrefine.specs import SpecError


def stored(run, *parts):
    p = run.joinpath(*parts)
    return p.read_bytes(), p.stat().st_mtime_ns


# --------------------------------------------------------------------------- #
# 1. a re-run never reports stale results                                      #
# --------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("finished") / "run"
    metrics = run_pipeline(grid_config(), run, progress=False)
    return run, metrics


def copy_run(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


def test_changed_spec_text_is_refused_then_recomputed_with_force(finished_run, tmp_path):
    run = copy_run(finished_run[0], tmp_path / "run")
    assert finished_run[1]["first_pass"]["specs"]["flame"]["found"] > 0
    specs = json.loads(json.dumps(BASE["specs"]))
    specs[0]["formula"] = "always(reward[i] + 20 >= 0)"  # flame made unfalsifiable
    cfg = grid_config(specs=specs)
    config_before = (run / "config.toml").read_text()
    with pytest.raises(RunDirError, match=r"spec 'flame'.*changed since phase 'falsify' ran; rerun with --force"):
        run_pipeline(cfg, run, progress=False)
    assert (run / "config.toml").read_text() == config_before  # a refusal writes nothing
    metrics = run_pipeline(cfg, run, progress=False, force=True)
    assert metrics["first_pass"]["specs"]["flame"]["found"] == 0
    assert json.loads((run / "metrics.json").read_text())["first_pass"]["specs"]["flame"]["found"] == 0


def test_another_policy_is_refused(finished_run, tmp_path):
    run = copy_run(finished_run[0], tmp_path / "run")
    cfg = grid_config()
    other = tmp_path / "other"
    policy, critic = new_networks(architecture_for(env_from(cfg, 1), cfg), 7)
    save_checkpoint(other, policy, critic, {"env": {"id": "gridworld", "options": cfg.env.options},
                                            "config": cfg.to_dict()})
    with pytest.raises(RunDirError, match="π_old"):
        run_pipeline(grid_config(run={"policy": str(other)}), run, progress=False)


def test_changed_refine_options_are_refused_and_name_the_section(finished_run, tmp_path):
    run = copy_run(finished_run[0], tmp_path / "run")
    with pytest.raises(RunDirError, match=r"\[refine\] .*phase 'type1'"):
        run_pipeline(grid_config(refine={"sub_iterations": 4}), run, progress=False)


def test_a_replay_change_redoes_only_the_replays(finished_run, tmp_path):
    run = copy_run(finished_run[0], tmp_path / "run")
    keep = [("falsify", "flame.jsonl"), ("phases", "falsify.json"), ("phases", "type1.json"),
            ("phases", "type2.json"), ("phases", "measure.json"), ("policies", "safe", "actor.pt")]
    before = {k: stored(run, *k) for k in keep}
    replays = stored(run, "phases", "replays.json")[1]
    metrics = run_pipeline(grid_config(run={"replay_every": 5}), run, progress=False)  # no --force needed
    assert {k: stored(run, *k) for k in keep} == before
    assert stored(run, "phases", "replays.json")[1] != replays  # the one phase redone
    assert metrics["first_pass"]["specs"] == finished_run[1]["first_pass"]["specs"]
    assert json.loads((run / "inputs.json").read_text())["phases"]["replays"]["[run] replay_every"]


def test_a_run_directory_of_an_older_version_is_refused(finished_run, tmp_path):
    run = copy_run(finished_run[0], tmp_path / "run")
    (run / "inputs.json").unlink()
    with pytest.raises(RunDirError, match="without input records"):
        run_pipeline(grid_config(), run, progress=False)


def test_sweep_refuses_a_finished_task_of_other_inputs(tmp_path):
    from marlrefine.sweep import run_sweep

    run_sweep(grid_config(), POLICY, tmp_path / "sw", seeds=1, methods=("random",), specs=("flame",),
              progress=False)
    specs = json.loads(json.dumps(BASE["specs"]))
    specs[0]["formula"] = "always(reward[i] + 20 >= 0)"
    with pytest.raises(RunDirError, match="finished with other inputs.*--force"):
        run_sweep(grid_config(specs=specs), POLICY, tmp_path / "sw", seeds=1, methods=("random",),
                  specs=("flame",), progress=False)
    agg = run_sweep(grid_config(specs=specs), POLICY, tmp_path / "sw", seeds=1, methods=("random",),
                    specs=("flame",), progress=False, force=True)
    assert agg["falsify"]["random"]["flame"]["distinct"]["mean"] == 0


# --------------------------------------------------------------------------- #
# 2. no name escapes the run directory                                         #
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("name", ["../../escape", "/tmp/abs", "a/b", "..", "", "x" * 65, "flame.png"])
def test_spec_names_that_would_become_paths_are_refused(name):
    specs = json.loads(json.dumps(BASE["specs"]))
    specs[0]["name"] = name
    with pytest.raises(ConfigError, match=r"specs\[0\].name .* is not a valid name") as e:
        grid_config(specs=specs)
    assert "\n" not in str(e.value)


def test_cli_refuses_an_escaping_spec_name_before_writing(tmp_path, capsys):
    data = grid_data()
    data["specs"][0]["name"] = "../escape"
    cfg = write_config(tmp_path / "c.toml", data)
    one_line_error(capsys, ["falsify", "--policy", POLICY, "--config", cfg, "--out", str(tmp_path / "out"),
                            "--quiet"], "not a valid name")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.toml"]


# --------------------------------------------------------------------------- #
# 3. one writer per store and run directory                                    #
# --------------------------------------------------------------------------- #
def hold_lock(directory):
    code = ("import sys, time; from marlrefine.rundir import DirectoryLock\n"
            "with DirectoryLock(sys.argv[1]):\n    print('held', flush=True)\n    time.sleep(120)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(directory)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_writer_is_refused_and_a_killed_holder_blocks_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["falsify", "--policy", POLICY, "--spec", "flame", "--method", "random", "--budget", "8", "--out",
            str(out), "--quiet"]
    holder = hold_lock(out)
    try:
        err = one_line_error(capsys, argv, f"'{out}' is in use by pid {holder.pid}")
        assert "use another --out" in err
        assert not (out / "falsify").exists()
    finally:
        os.kill(holder.pid, signal.SIGKILL)  # kill -9: the kernel drops the lock
        holder.wait()
    assert main(argv) == 0
    assert len((out / "falsify" / "flame.jsonl").read_text().splitlines()) == 1 + 8


def test_the_store_lock_holds_for_the_python_api_too(tmp_path):
    policy, _, cfg, _ = load_policy(POLICY)
    holder = hold_lock(tmp_path / "run" / "falsify")
    try:
        with pytest.raises(RunDirError, match="falsification store .* is in use by pid"):
            falsify_policy(cfg, policy, tmp_path / "run", ["flame"], progress=False)
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()


def test_the_same_process_cannot_take_a_held_lock_twice(tmp_path):
    with DirectoryLock(tmp_path):
        with pytest.raises(RunDirError, match="in use by pid"):
            with DirectoryLock(tmp_path):
                pass
    with DirectoryLock(tmp_path):  # released on exit
        pass


# --------------------------------------------------------------------------- #
# 4. the identity lives with the data                                           #
# --------------------------------------------------------------------------- #
@pytest.fixture
def grid_store(tmp_path):
    policy, _, _, _ = load_policy(POLICY)
    cfg = grid_config(falsify={"method": "random", "seed": 5})
    falsify_policy(cfg, policy, tmp_path / "run", ["flame"], progress=False)
    return policy, cfg, tmp_path / "run" / "falsify" / "flame.jsonl"


def test_resuming_with_another_seed_is_refused_without_any_sidecar(grid_store, capsys):
    policy, cfg, store = grid_store
    assert not list(store.parent.glob("*.meta.json"))  # nothing beside the store to delete
    other = grid_config(falsify={"method": "random", "seed": 6})
    with pytest.raises(StoreError, match="made with seed = 5, not 6"):
        falsify_policy(other, policy, store.parent.parent, ["flame"], progress=False)


def test_a_store_without_its_header_is_not_adopted(grid_store):
    policy, cfg, store = grid_store
    lines = store.read_bytes().splitlines(keepends=True)
    store.write_bytes(b"".join(lines[1:]))  # an old-format store, or a header deleted by hand
    with pytest.raises(StoreError, match="no marlrefine store header on line 1"):
        falsify_policy(cfg, policy, store.parent.parent, ["flame"], progress=False)


@pytest.mark.parametrize("line, why", [(b"42\n", "not an evaluation record (a JSON int"),
                                       (b'{"a": 1}\n', "not an evaluation record (no 'index'"),
                                       (b"{not json\n", "not valid JSON")])
def test_a_damaged_store_is_one_line(grid_store, line, why):
    policy, cfg, store = grid_store
    with open(store, "ab") as fh:
        fh.write(line)
    with pytest.raises(StoreError, match=re.escape(f"line 18 is {why}")) as e:
        falsify_policy(cfg, policy, store.parent.parent, ["flame"], progress=False)
    assert "\n" not in str(e.value)


def test_a_torn_last_line_is_cut_with_a_note(grid_store, caplog):
    policy, cfg, store = grid_store
    full = store.read_bytes()
    store.write_bytes(full[:-30])  # the last line torn mid-write
    with caplog.at_level(logging.WARNING, logger="marlrefine"):
        falsify_policy(cfg, policy, store.parent.parent, ["flame"], progress=False)
    notes = [r.getMessage() for r in caplog.records]
    assert any("cut a torn last line" in n and "an incomplete batch of 7 evaluations" in n for n in notes), notes
    assert store.read_bytes() == full  # the batch was evaluated again, identically


def test_a_corrupt_header_is_one_line(tmp_path):
    path = tmp_path / "s.jsonl"
    path.write_text('{"store": "marlrefine-evaluations/1", "identity": 3}\n')
    with pytest.raises(StoreError, match="line 1 is a header without an identity"):
        EvaluationStore(path, {"seed": 1}).load()


# --------------------------------------------------------------------------- #
# 5. tracebacks become one line                                                #
# --------------------------------------------------------------------------- #
def test_no_specs_is_one_line_in_falsify_and_run(tmp_path, capsys):
    data = grid_data()
    data.pop("specs")
    cfg = write_config(tmp_path / "c.toml", data)
    one_line_error(capsys, ["falsify", "--policy", POLICY, "--config", cfg, "--out", str(tmp_path / "f"),
                            "--quiet"], "has no [[specs]]")
    one_line_error(capsys, ["run", cfg, "--out", str(tmp_path / "r"), "--quiet"], "has no [[specs]]")


@pytest.mark.parametrize("formula, match", [
    ("always(" + "not " * 5000 + "(dist[i,j] > 0))", "characters, at most 10000"),
    ("always(" + "+".join(["dist[i,j]"] * 20000) + " > 0)", "characters, at most 10000"),
    ("always(" + "+".join(["dist[i,j]"] * 900) + " > 0)", "nests more than 200 levels"),
    ("always(" + "not " * 1000 + "(dist[i,j] > 0))", "nests more than 200 levels"),
])
def test_huge_or_deep_formulas_are_one_line(formula, match):
    specs = json.loads(json.dumps(BASE["specs"]))
    specs[1]["formula"] = formula
    with pytest.raises(SpecError, match=match) as e:
        grid_config(specs=specs)
    assert "\n" not in str(e.value)


def test_unusable_output_paths_are_one_line(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    base = ["falsify", "--policy", POLICY, "--spec", "flame", "--budget", "8", "--quiet"]
    one_line_error(capsys, base + ["--out", str(afile)], "is a file, not a directory")
    one_line_error(capsys, base + ["--out", str(afile / "sub")], "cannot create --out")
    locked = tmp_path / "ro"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if not os.access(locked, os.W_OK):  # root can write anywhere
            one_line_error(capsys, base + ["--out", str(locked / "x")], "cannot create --out")
    finally:
        locked.chmod(0o700)
    # evaluate --json into a folder that does not exist yet: the folder is made
    target = tmp_path / "new" / "deeper" / "ev.json"
    assert main(["evaluate", "--policy", POLICY, "--episodes", "2", "--json", str(target)]) == 0
    assert json.loads(target.read_text())["episodes"] == 2
    one_line_error(capsys, ["evaluate", "--policy", POLICY, "--episodes", "2", "--json", str(tmp_path)],
                   "is a directory; pass a file path")


@pytest.mark.parametrize("policy, match", [
    ({"hidden": ["a"]}, "policy.hidden must be a non-empty list"),
    ({"hidden": [-3]}, "policy.hidden must be a non-empty list"),
    ({"hidden": []}, "policy.hidden must be a non-empty list"),
    ({"activation": "swish"}, "policy.activation must be one of relu, tanh"),
    ({"log_std_init": float("nan")}, "'policy.log_std_init' must be a finite number"),
])
def test_bad_policy_sections_are_one_line_in_train(tmp_path, capsys, policy, match):
    cfg = write_config(tmp_path / "c.toml", grid_data(policy=policy))
    one_line_error(capsys, ["train", cfg, "--iterations", "1", "--out", str(tmp_path / "p"), "--quiet"], match)


def test_a_layout_of_another_size_than_the_checkpoint_is_one_line(tmp_path, capsys):
    small = grid_data(env={"layout": ["....G", ".....", "..F..", "##.#."]})
    cfg = write_config(tmp_path / "c.toml", small)
    for cmd in (["falsify", "--out", str(tmp_path / "f"), "--quiet"], ["evaluate", "--episodes", "2"]):
        one_line_error(capsys, [cmd[0], "--policy", POLICY, "--config", cfg, *cmd[1:]],
                       "was made for observation size 61, but the config's env 'gridworld' has 41")


def test_env_that_is_not_a_table():
    with pytest.raises(ConfigError, match=r"'env' must be the \[env\] table, got 5"):
        parse_config({**grid_data(), "env": 5})
    with pytest.raises(ConfigError, match="id must be a string"):
        parse_config({**grid_data(), "env": {"id": 5}})
    with pytest.raises(ConfigError, match="'specs' must be a list"):
        parse_config({**grid_data(), "specs": "flame"})


def test_episode_and_iteration_counts(tmp_path, capsys):
    for n in ("0", "-3"):
        one_line_error(capsys, ["evaluate", "--policy", POLICY, "--episodes", n], "--episodes must be >= 1")
    one_line_error(capsys, ["train", "configs/gridworld.toml", "--iterations", "-2", "--out", str(tmp_path / "n"),
                            "--quiet"], "train.iterations must be in [0, 10,000,000], got -2")
    assert main(["train", "configs/gridworld.toml", "--iterations", "0", "--out", str(tmp_path / "p"),
                 "--quiet"]) == 0
    assert "no iterations trained" in capsys.readouterr().out
    assert (tmp_path / "p" / "actor.pt").exists()


# --------------------------------------------------------------------------- #
# 6. nonsense is refused, not silently accepted                                 #
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("sections, match", [
    ({"falsify": {"exclusion_radius": float("nan")}}, "'falsify.exclusion_radius' must be a finite number"),
    ({"refine": {"neighbourhood": float("inf")}}, "'refine.neighbourhood' must be a finite number"),
    ({"env": {"horizon": 2.5}}, "option 'horizon' must be an integer"),
    ({"env": {"layout": "....G"}}, "option 'layout' must be a list"),
    ({"env": {"layout": ["#G"]}}, "no valid start cell"),
])
def test_nonsense_values_are_refused(sections, match):
    with pytest.raises(ValueError, match=match) as e:
        grid_config(**sections)
    assert "\n" not in str(e.value)


def test_a_formula_that_divides_by_zero_is_an_error_not_a_counterexample(tmp_path):
    specs = [{"name": "ratio", "scope": "mutual", "formula": "always(dist[i,j] / (row[i] - row[i]) > 0)"}]
    cfg = grid_config(specs=specs)
    policy = load_policy(POLICY)[0]
    with pytest.raises(SpecError, match=r"spec 'ratio': robustness is (nan|-?inf) at step 0 .*divides by zero"):
        falsify_policy(cfg, policy, tmp_path / "run", progress=False)
    store = tmp_path / "run" / "falsify" / "ratio.jsonl"
    assert len(store.read_text().splitlines()) == 1  # the header only: nothing non-finite was stored


def test_a_budget_below_the_store_size_is_said(grid_store, caplog):
    policy, cfg, store = grid_store
    smaller = grid_config(falsify={"method": "random", "seed": 5, "budget": 8})
    with caplog.at_level(logging.WARNING, logger="marlrefine"):
        res = falsify_policy(smaller, policy, store.parent.parent, ["flame"], progress=False)
    assert res["flame"].evaluations == 16
    assert any("already holds 16 evaluations, more than the budget of 8" in r.getMessage() for r in caplog.records)


# --------------------------------------------------------------------------- #
# 7. messages that say what is wrong                                           #
# --------------------------------------------------------------------------- #
def test_resuming_with_another_method_names_the_method(tmp_path, capsys):
    base = ["falsify", "--policy", POLICY, "--spec", "flame", "--budget", "8", "--out", str(tmp_path), "--quiet"]
    assert main(base + ["--method", "bo"]) == 0
    capsys.readouterr()
    one_line_error(capsys, base + ["--method", "random"], "made with method = 'bo', not 'random'; rerun with "
                                                          "--method bo")


def test_a_checkpoint_of_another_env_is_reported_as_such(tmp_path, capsys):
    cfg = write_config(tmp_path / "c.toml", grid_data(run={"policy": "policies/cacc"}))
    one_line_error(capsys, ["run", cfg, "--out", str(tmp_path / "r"), "--quiet"],
                   "policy 'policies/cacc' was trained on 'cacc', the config is for 'gridworld'")
    one_line_error(capsys, ["falsify", "--policy", "policies/cacc", "--config", "configs/gridworld.toml",
                            "--out", str(tmp_path / "f"), "--quiet"], "was trained on 'cacc'")


def test_help_texts_say_where_defaults_come_from():
    sub = build_parser()._subparsers._group_actions[0].choices
    helps = {(name, a.dest): a.help for name, p in sub.items() for a in p._actions}
    assert "the config's falsify.budget" in helps[("falsify", "budget")]
    assert helps[("evaluate", "seed")] and helps[("refine", "quiet")]
    assert len(helps) > 50 and all(h for (name, dest), h in helps.items() if dest != "help"), \
        [k for k, h in helps.items() if not h and k[1] != "help"]


# --------------------------------------------------------------------------- #
# what already held and must keep holding: kill -9 of `run`, then the same command #
# --------------------------------------------------------------------------- #
def test_run_killed_mid_refinement_then_rerun_equals_an_uninterrupted_run(tmp_path):
    cfg = write_config(tmp_path / "c.toml", grid_data(refine={"sub_iterations": 30}))
    cmd = [sys.executable, "-m", "marlrefine.cli", "run", cfg, "--quiet", "--out"]
    ref = subprocess.run(cmd + [str(tmp_path / "ref")], capture_output=True, text=True)
    assert ref.returncode == 0, ref.stderr
    killed = tmp_path / "killed"
    proc = subprocess.Popen(cmd + [str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (killed / "logs" / "sub.csv").exists():
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)  # in Type-1, after falsification
    proc.wait()
    assert (killed / "phases" / "falsify.json").exists() and not (killed / "phases" / "type2.json").exists()
    again = subprocess.run(cmd + [str(killed)], capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    for name in ("falsify", "initial", "type1", "type2", "measure"):
        a, b = (json.loads((d / "phases" / f"{name}.json").read_text()) for d in (tmp_path / "ref", killed))
        assert without_seconds(a) == without_seconds(b), name
    for rel in ("falsify/flame.jsonl", "falsify/collision.jsonl", "counterexamples.json",
                "policies/updated/actor.pt", "policies/safe/actor.pt"):
        assert (killed / rel).read_bytes() == (tmp_path / "ref" / rel).read_bytes(), rel
    a, b = (json.loads((d / "metrics.json").read_text()) for d in (tmp_path / "ref", killed))
    assert without_seconds(a) == without_seconds(b)


def test_falsifying_twice_into_one_directory_in_one_process_with_forked_env_workers(tmp_path):
    """The loop falsifies into a directory this process wrote before; forked env workers (n_workers
    = 2) inherited the store lock's descriptor, and once kept it locked against this process."""
    from marlrefine.builders import env_from
    from marlrefine.config import load_config

    cfg = load_config("configs/multiwalker.toml")
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, options={**cfg.env.options, "horizon": 20,
                                                                             "n_workers": 2}),
                              falsify=dataclasses.replace(cfg.falsify, method="random", budget=4, batch=4))
    policy, _ = new_networks(architecture_for(env_from(cfg, 1), cfg), 0)
    first = falsify_policy(cfg, policy, tmp_path / "run", ["fall"], progress=False, plots=False)
    again = falsify_policy(cfg, policy, tmp_path / "run", ["fall"], progress=False, plots=False)
    assert again["fall"].records == first["fall"].records
