"""The counterexample-guided loop (marlrefine.loop): rounds, the stopping rule with its
confirmation campaign, the union of counterexamples, resume mid-round."""

import json
import shutil

import numpy as np
import pytest

from conftest import POLICY, grid_config, grid_data, without_seconds
from marlrefine.builders import specs_from
from marlrefine.config import parse_config
from marlrefine.loop import recoverable, union
from marlrefine.pipeline import run_pipeline
from marlrefine.records import Counterexample
from marlrefine.rl.checkpoint import load_checkpoint


def cex(spec, row0, col0, row1, col1, seed=0):
    return Counterexample(spec, {"row0": row0, "col0": col0, "row1": row1, "col1": col1}, seed, -1.0, [-1.0], 1,
                          [0], "bo", 0, "type1", "type1", False, False)


def test_union_keeps_the_known_then_the_new_and_clears_the_classes():
    a, b = cex("flame", 5, 0, 5, 1), cex("flame", 4, 0, 5, 1)
    out = union([a], [b, a, b])
    assert [c.params for c in out] == [a.params, b.params]
    assert all(c.cls is None and c.corrected_by is None and c.violated_after_type2 is None for c in out)
    assert len(union([a], [cex("collision", 5, 0, 5, 1)])) == 2  # another spec is another counterexample
    assert len(union([a], [cex("flame", 5, 0, 5, 1, seed=3)])) == 2  # and another seed


def test_recoverable_uses_every_spec_like_the_counterexample_table():
    """Two agents on the same cell violate collision at step 0 (irrecoverable); the flame spec
    alone would call a later violation of the same start recoverable, the loop does not."""
    cfg = grid_config()
    policy = load_checkpoint(POLICY)[0]
    same_cell = cex("flame", 5, 0, 5, 0)
    specs = specs_from(cfg)
    assert recoverable(cfg, policy, specs, [same_cell]) == []
    found = recoverable(cfg, policy, specs, [cex("flame", 2, 1, 5, 4), same_cell])
    assert all(c.params != same_cell.params for c in found)


def test_a_policy_without_counterexamples_is_clean_after_the_confirmation_campaign(tmp_path):
    cfg = grid_config(specs=[{"name": "lenient", "scope": "local", "formula": "always(reward[i] + 100 >= 0)"}],
                      loop={"max_rounds": 3, "confirm_method": "random"}, refine={"retest": True})
    m = run_pipeline(cfg, tmp_path / "run", progress=False)
    loop = m["loop"]
    assert loop["clean"] and loop["refinement_rounds"] == 1 and len(loop["rounds"]) == 1
    confirm = loop["rounds"][0]["confirm"]
    assert confirm["method"] == "random" and confirm["recoverable"] == 0 and confirm["found"] == {"lenient": 0}
    assert (tmp_path / "run" / "confirm" / "falsify" / "lenient.jsonl").exists()
    assert (tmp_path / "run" / "policies" / "final" / "actor.pt").read_bytes() == \
        (tmp_path / "run" / "policies" / "safe" / "actor.pt").read_bytes()
    assert "## The loop" in (tmp_path / "run" / "report.md").read_text()
    # the certify phase: both policies enumerated exactly on the grid, never violating this spec
    cert = m["certificate"]
    assert set(cert) == {"old", "final"}
    for policy in cert.values():
        assert policy["lenient"] == {"p": 0.0, "low": 0.0, "high": 0.0, "rollouts": 625, "method": "exact",
                                     "violations": 0, "estimated_from": 625}
    assert (tmp_path / "run" / "certify" / "final" / "certificate.json").exists()
    assert "## Certificate" in (tmp_path / "run" / "report.md").read_text()


@pytest.fixture(scope="module")
def two_rounds(tmp_path_factory):
    """A grid loop of 2 refinement rounds (tiny budgets: it does not come back clean)."""
    path = tmp_path_factory.mktemp("loop") / "run"
    metrics = run_pipeline(grid_config(loop={"max_rounds": 2}, falsify={"budget": 24}), path, progress=False)
    return path, metrics


def test_rounds_refine_the_union_and_measure_against_pi_old(two_rounds):
    path, m = two_rounds
    loop = m["loop"]
    assert loop["max_rounds"] == 2 and len(loop["rounds"]) == 2
    first, second = loop["rounds"]
    assert first["campaign"] == "retest" and second["campaign"] == "rounds/1/retest"
    round0 = json.loads((path / "counterexamples.json").read_text())
    round1 = json.loads((path / "rounds" / "1" / "counterexamples.json").read_text())
    assert round1[:len(round0)] == round0  # the union starts with round 0's, as falsify wrote them
    assert round0 and all(c["class"] is None for c in round0 + round1)  # classes are in phases/classify.json
    assert first["refined_on"] == len(round1) == len(round0) + first["recoverable"]
    assert first["distance"]["n"] == 16 + len(round1)  # nominal starts + the union, against π_old
    assert second["refined_on"] is None  # max_rounds refinements done: the last campaign only looks
    # π_final: the policy whose campaign found the fewest recoverable counterexamples (earlier on ties)
    scores = [r["recoverable"] + (r["confirm"]["recoverable"] if r["confirm"] else 0) for r in loop["rounds"]]
    assert loop["final_round"] == 1 + scores.index(min(scores))
    chosen = path / ("policies" if loop["final_round"] == 1 else "rounds/1/policies") / "safe" / "actor.pt"
    assert (path / "policies" / "final" / "actor.pt").read_bytes() == chosen.read_bytes()
    # metrics.json leads with π_final: its figures are those of the round that made it
    final, keys = m["final"], list(m)
    assert keys[:3] == ["env", "policy", "final"] and keys.index("first_pass") > keys.index("final")
    assert final["index"] == loop["final_round"] and final["policy"] == "policies/final"
    made_by = m["first_pass"] if final["index"] == 1 else first
    assert final["distance"] == made_by["distance"] and final["return_kept"] == made_by["return_kept"]
    assert final["classes"] == made_by["classes"] and sum(final["classes"].values()) == (
        len(round0) if final["index"] == 1 else first["refined_on"])
    assert final["certificate"] == m["certificate"]["final"]
    report = (path / "report.md").read_text()
    assert report.index(f"## π_final = π_{final['index']}") < report.index("## First pass")
    # where the time went: every round's trainers and campaigns, from their own records and stores
    cost = m["cost"]
    assert [r["round"] for r in cost["rounds"]] == [0, 1] and "## Where the time went" in report
    for r, directory in zip(cost["rounds"], (path, path / "rounds" / "1"), strict=True):
        t1 = json.loads((directory / "phases" / "type1.json").read_text())
        t2 = json.loads((directory / "phases" / "type2.json").read_text())
        assert r["refinement_env_steps"] == t1["steps_sub"] + t1["steps_update"] + t2["steps"] > 0
        stores = list((directory / "retest" / "falsify").glob("*.jsonl"))
        records = [json.loads(x) for s in stores for x in s.read_text().splitlines()[1:]]
        assert r["phases"]["campaign"]["env_steps"] == sum(x["steps"] for x in records) > 0
        assert all(0 < x["steps"] <= 10 for x in records)  # an episode's steps, at most the grid's horizon
        # the round's refinement phases' wall time: the training in them, and the checks around it
        walls = {name: json.loads((directory / "phases" / f"{name}.json").read_text())["wall_seconds"]
                 for name in ("initial", "type1", "type2", "classify")}
        assert walls["type1"] >= sum(t1["seconds"].values()) and walls["type2"] >= t2["seconds"]
        trained = sum(r["phases"][p]["seconds"] for p in ("pi_sub", "alg2", "type2"))
        assert r["phases"]["checks"]["seconds"] == pytest.approx(sum(walls.values()) - trained, abs=2e-3)
    assert "| 1 | replays, anchors and checks around them |" in report
    assert cost["total"]["env_steps"] == sum(p["env_steps"] or 0 for r in cost["rounds"] for p in r["phases"].values())
    # a rerun continues: nothing is recomputed, the record is the same
    again = run_pipeline(grid_config(loop={"max_rounds": 2}, falsify={"budget": 24}), path, progress=False)
    assert without_seconds(again["loop"]) == without_seconds(loop)


def test_round_one_starts_its_sub_policy_from_round_zeros_and_records_its_update_rounds(two_rounds):
    """[refine] sub_warm_start: round k's π_sub starts from round k-1's trained one (off: from
    π_k's or fresh networks, as round 0); Alg. 2 records the rounds it ran (update_check)."""
    import torch

    from marlrefine.phases import RoundContext
    from marlrefine.run_store import RunDir

    path, m = two_rounds
    for warm in (True, False):
        cfg = grid_config(loop={"max_rounds": 2}, falsify={"budget": 24}, refine={"sub_warm_start": warm})
        run = RunDir(path, cfg, progress=False)
        ctx = RoundContext(run, 1, [], {"old": run.load_policy("safe"), "start": run.load_policy("safe")})
        start, _ = ctx.sub_networks()
        trained, _ = run.load_policy("sub")
        same = all(torch.equal(a, b) for a, b in zip(start.state_dict().values(), trained.state_dict().values()))
        assert same == warm
    t1 = json.loads((path / "phases" / "type1.json").read_text())
    assert t1["steps_sub"] > 0 and 1 <= t1["update_rounds"] <= grid_config().refine.update_rounds


def test_a_loop_killed_in_round_one_continues_there_to_the_same_end(two_rounds, tmp_path):
    path, m = two_rounds
    cut = tmp_path / "run"
    shutil.copytree(path, cut)
    # as if killed during round 1's Type-2: its result, π_safe and everything after are missing
    for p in ("phases/loop.json", "metrics.json", "report.md", "phases/replays.json", "policies/final",
              "rounds/1/phases/type2.json", "rounds/1/policies/safe", "rounds/1/phases/classify.json",
              "rounds/1/phases/measure.json", "rounds/1/retest", "rounds/1/phases/retest.json"):
        target = cut / p
        shutil.rmtree(target) if target.is_dir() else target.unlink()
    resumed = run_pipeline(grid_config(loop={"max_rounds": 2}, falsify={"budget": 24}), cut, progress=False)
    assert without_seconds(resumed["loop"]) == without_seconds(m["loop"])
    for f in ("policies/final/actor.pt", "rounds/1/policies/safe/actor.pt", "rounds/1/retest/falsify/flame.jsonl"):
        assert (cut / f).read_bytes() == (path / f).read_bytes(), f


def test_raising_max_rounds_continues_the_loop_from_its_last_round(two_rounds, tmp_path):
    """max_rounds 2 -> 3 on a finished run: no --force needed, the rounds done are kept as they
    are, and the loop goes on from there to the same end as a run made with 3 from the start."""
    path, m = two_rounds
    more = tmp_path / "run"
    shutil.copytree(path, more)
    kept = (more / "rounds" / "1" / "policies" / "safe" / "actor.pt").stat().st_mtime_ns
    again = run_pipeline(grid_config(loop={"max_rounds": 3}, falsify={"budget": 24}), more, progress=False)
    assert (more / "rounds" / "1" / "policies" / "safe" / "actor.pt").stat().st_mtime_ns == kept
    assert len(again["loop"]["rounds"]) == 3 and again["loop"]["max_rounds"] == 3
    assert without_seconds(again["loop"]["rounds"][0]) == without_seconds(m["loop"]["rounds"][0])
    fresh = run_pipeline(grid_config(loop={"max_rounds": 3}, falsify={"budget": 24}), tmp_path / "fresh",
                         progress=False)
    assert without_seconds(fresh["loop"]) == without_seconds(again["loop"])


def test_max_rounds_is_validated():
    with pytest.raises(ValueError, match=r"loop.max_rounds must be in \[1, 100\], got 0"):
        parse_config(grid_data(loop={"max_rounds": 0}), "t.toml")
    with pytest.raises(ValueError, match="loop.confirm_method must be"):
        parse_config(grid_data(loop={"confirm_method": "grid"}), "t.toml")
    assert grid_config(loop={"max_rounds": 3}).loop.max_rounds == 3  # a valid value is kept as given


def test_guard_starts_are_nominal_starts_the_policy_passes(tmp_path):
    """Type-2's guard: nominal starts on which π_updated violates nothing and reaches the goal."""
    from marlrefine.builders import env_from
    from marlrefine.phases import RoundContext, guard_starts
    from marlrefine.refine.classify import replay
    from marlrefine.run_store import RunDir

    policy = load_checkpoint(POLICY)[0]
    cfg = grid_config(refine={"guard_episodes": 64})
    params, seeds = guard_starts(RoundContext(RunDir(tmp_path, cfg, False), 0, [], {}), policy)
    assert 0 < len(params) < 64  # the shipped policy fails some nominal starts
    r = replay(env_from(cfg, 8), policy, specs_from(cfg), params, seeds)
    assert not r.violated.any() and r.success.all()
    off = grid_config(refine={"guard_episodes": 0})
    assert len(guard_starts(RoundContext(RunDir(tmp_path, off, False), 0, [], {}), policy)[0]) == 0


def test_a_finite_space_guards_every_valid_start_the_policy_passes_once(tmp_path):
    """With guard_episodes >= the box's points, the grid world's guard is exact: each valid start
    on which π_old violates nothing and reaches the goal, once (ground truth: all 625 replayed)."""
    from marlrefine.builders import env_from
    from marlrefine.phases import RoundContext, guard_starts
    from marlrefine.refine.classify import replay
    from marlrefine.run_store import RunDir

    policy = load_checkpoint(POLICY)[0]
    cfg = grid_config(refine={"guard_episodes": 1000})  # the box holds 6 x 5 x 6 x 5 = 900 points
    params, _ = guard_starts(RoundContext(RunDir(tmp_path, cfg, False), 0, [], {}), policy)
    space = env_from(cfg, 1).param_space
    every = space.enumerate()
    r = replay(env_from(cfg, 64), policy, specs_from(cfg), every, np.zeros(len(every), np.int64))
    passed = every[~r.violated & r.success]
    assert len(every) == 625 and len(np.unique(params, axis=0)) == len(params)
    assert sorted(map(tuple, params)) == sorted(map(tuple, passed))


def test_region_starts_join_type1_and_leave_the_default_inputs_alone(tmp_path):
    """[refine] region_starts: Type-1 also trains from GP-predicted violations, and the option is
    part of Type-1's inputs (not of the campaign's)."""
    from marlrefine.phases import PHASES
    from marlrefine.run_store import phase_inputs

    m = run_pipeline(grid_config(refine={"region_starts": 4}), tmp_path / "run", progress=False)
    type1 = json.loads((tmp_path / "run" / "phases" / "type1.json").read_text())
    assert 0 < type1["region_starts"] <= 8  # up to 4 per spec
    assert set(m["first_pass"]["specs"]) == {"flame", "collision"}  # the pass completed
    on, off = phase_inputs(grid_config(refine={"region_starts": 4}), PHASES), phase_inputs(grid_config(), PHASES)
    assert on["type1"] != off["type1"] and on["falsify"] == off["falsify"]


def test_the_runs_certificate_of_pi_final_adds_stages_until_it_lies_below_pi_olds(tmp_path):
    """[certify] max_rollouts: π_final's rollouts come in uniform stages of `samples` until its
    P(any) interval lies below π_old's lower end (here at once: the grid's π_old fails about half
    of the starts), its intervals at the Bonferroni level; the report and metrics say so."""
    cfg = grid_config(certify={"method": "mc", "samples": 50, "max_rollouts": 200})
    m = run_pipeline(cfg, tmp_path / "run", progress=False)
    old, final = m["certificate"]["old"], m["certificate"]["final"]
    assert old["any"]["method"] == "mc" and old["any"]["rollouts"] == 50 and "sequential" not in old
    seq = final["sequential"]
    assert seq["below"] == old["any"]["low"] and seq["max_samples"] == 200 and seq["looks"] == 4
    assert seq["level"] == pytest.approx(1 - 0.05 / 4)
    assert final["any"]["rollouts"] == 50 * seq["stages"]
    separated = final["any"]["high"] < old["any"]["low"]
    assert seq["stopped"] == ("separated" if separated else "max_samples")
    assert separated or seq["stages"] == 4
    report = (tmp_path / "run" / "report.md").read_text()
    assert "π_final was certified in uniform stages" in report and m["final"]["certificate"] == final
    with pytest.raises(ValueError, match="max_rollouts must be 0"):
        grid_config(certify={"samples": 50, "max_rollouts": 20})


def test_rule_starts_are_failures_of_pi_k_inside_its_failure_rules(tmp_path):
    """[refine] rule_starts: draws inside the failure rules fitted on the campaign on π_k; the
    ones returned are exactly those π_k violates after the initial state (an independent replay
    in another batch size agrees), all inside the rule's box; a finite space draws none."""
    import numpy as np

    from marlrefine.builders import env_from
    from marlrefine.config import load_config
    from marlrefine.phases import RoundContext
    from marlrefine.refine.classify import replay
    from marlrefine.run_store import RunDir

    base = load_config("configs/cacc.toml")
    cfg = parse_config({**base.to_dict(), "refine": {**base.to_dict()["refine"], "rule_starts": 48}}, "t.toml")
    space = cfg.probe_env.param_space
    rng = np.random.default_rng(0)
    params = np.concatenate([space.sample(200, rng), space.low + (space.high - space.low) * np.column_stack(
        [rng.uniform(0.98, 1, 40), rng.random(40), rng.uniform(0.95, 1, 40), rng.random(40)])])
    corner = (params[:, 0] >= 4.9) & (params[:, 2] >= 0.9)  # mid_offset, mid_speed: where CACC collides
    store = tmp_path / "falsify" / "collision.jsonl"
    store.parent.mkdir(parents=True)
    lines = [json.dumps({"header": True})] + [json.dumps({
        "index": k, "batch": k // 8, "batch_size": 8, "params": dict(zip(space.names, map(float, p))), "seed": k,
        "robustness": -0.1 if bad else 1.0, "conjuncts": [-0.1 if bad else 1.0], "violated": bool(bad),
        "violation_step": 10 if bad else -1}) for k, (p, bad) in enumerate(zip(params, corner))]
    store.write_text("\n".join(lines) + "\n")
    policy = load_checkpoint("policies/cacc")
    rules = RoundContext(RunDir(tmp_path, cfg, False), 0, [], {"old": policy, "start": policy}).rule_failures
    assert rules.rules >= 1 and rules.drawn >= 48 - rules.rules
    assert 0 < len(rules.params) < rules.drawn  # π_old passes most of the box it fails in
    assert (rules.params[:, 0] >= 4.5).all() and (rules.params[:, 2] >= 0.5).all()  # inside the corner's box
    again = replay(env_from(cfg, 7), policy[0], specs_from(cfg), rules.params, rules.seeds)
    assert again.recoverable.all()
    grid = grid_config(refine={"rule_starts": 48})
    assert not len(RoundContext(RunDir(tmp_path / "g", grid, False), 0, [], {}).rule_failures.params)


def test_face_starts_are_the_counterexamples_moved_onto_the_faces_that_pi_k_fails(tmp_path):
    """[refine] face_starts: a recoverable counterexample within `neighbourhood` of the box's faces
    is moved onto them; the moved starts returned are exactly those π_k violates after the initial
    state (an independent replay in another batch size agrees); off, or far from every face, none."""
    from types import SimpleNamespace

    import numpy as np

    from marlrefine.builders import env_from
    from marlrefine.config import load_config
    from marlrefine.phases import RoundContext
    from marlrefine.refine.classify import replay
    from marlrefine.run_store import RunDir

    base = load_config("configs/cacc.toml")
    assert base.refine.face_starts and base.refine.neighbourhood == 0.05
    points = {"corner": [4.99, 1.5, 0.99, 0.0], "inside": [2.5, 1.5, 0.0, 0.0], "safe face": [0.1, 1.5, -0.97, 0.0]}
    names = base.probe_env.param_space.names  # mid_offset, rear_offset, mid_speed, rear_speed
    cexs = [Counterexample("collision", dict(zip(names, p)), 7 + k, -0.01, [-0.01], 10, [[0, 1]], "bo", k)
            for k, p in enumerate(points.values())]
    policy = load_checkpoint("policies/cacc")

    def faces(cfg):
        ctx = RoundContext(RunDir(tmp_path / str(cfg.refine.face_starts), cfg, False), 0, cexs,
                           {"old": policy, "start": policy})
        ctx.records["initial"] = SimpleNamespace(recoverable=np.ones(len(cexs), bool))
        return ctx.face_failures

    params, seeds = faces(base)
    np.testing.assert_array_equal(params, [[5.0, 1.5, 1.0, 0.0]])  # the safe face's start (0, 1.5, -1, 0) passes
    assert seeds.tolist() == [7]
    assert replay(env_from(base, 3), policy[0], specs_from(base), params, seeds).recoverable.all()
    off = parse_config({**base.to_dict(), "refine": {**base.to_dict()["refine"], "face_starts": False}}, "t.toml")
    assert not len(faces(off)[0])
    space = base.probe_env.param_space
    moved = space.onto_faces(np.array([[0.1, 2.95, 0.5, -1.0], [2.5, 1.5, 0.0, 0.0]]), 0.05)
    np.testing.assert_array_equal(moved, [[0.0, 3.0, 0.5, -1.0], [2.5, 1.5, 0.0, 0.0]])


def test_margin_rule_starts_and_sub_std_are_type1_inputs_and_off_by_default():
    """[refine] margin, rule_starts and sub_std change Type-1's inputs, not the campaign's; off,
    they are left out of the digests so that earlier runs still match."""
    from marlrefine.phases import PHASES
    from marlrefine.run_store import phase_inputs

    off = phase_inputs(grid_config(), PHASES)
    for option in ({"margin": 0.5}, {"rule_starts": 8}, {"sub_std": 0.05},
                   {"face_starts": True, "neighbourhood": 0.05}):
        on = phase_inputs(grid_config(refine=option), PHASES)
        assert on["type1"] != off["type1"] and on["falsify"] == off["falsify"]
    assert phase_inputs(grid_config(refine={"margin": 0.0, "rule_starts": 0, "sub_std": 0.0, "face_starts": False}),
                        PHASES) == off
    with pytest.raises(ValueError, match="face_starts moves counterexamples within neighbourhood"):
        grid_config(refine={"face_starts": True})
    with pytest.raises(ValueError, match=r"refine.margin must be in \[0, "):
        grid_config(refine={"margin": -1.0})


def test_the_round_certificate_keeps_a_round_only_if_it_is_no_worse(tmp_path):
    """[loop] certificate_rollouts on the grid world: each round's certificate is exact (every
    valid start) for π_old, the policy refined and the refined one; the refined one is kept only
    if its P(any) is no higher, and the next campaign falsifies whichever was kept."""
    import numpy as np

    from marlrefine.experiment import evaluate_policy

    cfg = grid_config(loop={"max_rounds": 3, "certificate_rollouts": 1}, falsify={"budget": 24})
    path = tmp_path / "run"
    m = run_pipeline(cfg, path, progress=False)
    loop = m["loop"]
    points = cfg.probe_env.param_space.grid(limit=10_000)
    specs = specs_from(cfg)

    def where(policy):  # a row's checkpoint: inside the run, or π_old's own directory (absolute)
        return path / policy if not policy.startswith("/") else type(path)(policy)

    def p_any(checkpoint):
        out = evaluate_policy(cfg, load_checkpoint(checkpoint)[0], params=points, seed=0, specs=specs)
        return float(np.mean(np.any([out.specs[s.name].violated for s in specs], axis=0)))

    rows, certs = loop["rounds"], loop["certificates"]
    assert len(certs) == loop["refinement_rounds"]
    old = p_any(POLICY)
    tested = type(path)(POLICY).resolve()
    for k, cert in enumerate(certs):
        made = path / ("policies" if k == 0 else f"rounds/{k}/policies") / "safe"
        assert cert["method"] == "exact" and cert["old"]["p"] == old
        assert cert["start"]["p"] == p_any(tested) and cert["new"]["p"] == p_any(made)
        assert cert["kept"] == (cert["new"]["p"] <= cert["start"]["p"])
        tested = made if cert["kept"] else tested
        if k < len(rows):  # the campaign after round k falsified the policy kept
            assert where(rows[k]["policy"]) == tested and rows[k]["certificate"]["kept"] == cert["kept"]
    chosen = where(rows[loop["final_round"] - 1]["policy"])
    assert (path / "policies" / "final" / "actor.pt").read_bytes() == (chosen / "actor.pt").read_bytes()
    report = (path / "report.md").read_text()
    assert "Round certificates" in report and f"| 0 | 625 | exact | {100 * old:.3g} % [" in report
    assert [r["round"] for r in m["cost"]["rounds"] if "round_certificate" in r["phases"]] == list(range(len(certs)))
    again = run_pipeline(cfg, path, progress=False)  # a rerun recomputes nothing: the same record
    assert without_seconds(again["loop"]) == without_seconds(loop)


def test_a_final_policy_certified_worse_than_pi_old_is_flagged():
    """The report's and the CLI's warning: an interval of π_final wholly above π_old's (or an exact
    rate above it), per spec and for any; overlapping intervals or a better π_final say nothing."""
    from marlrefine.report.markdown import worse_than_old_text

    def est(p, low, high, method="mc"):
        return {"p": p, "low": low, "high": high, "method": method, "rollouts": 800}

    # the multiwalker run of 2026-12-18: falls 5.38 % [3.92, 7.17] -> 9.75 % [7.78, 12.02]
    certificate = {"old": {"fall": est(0.0538, 0.0392, 0.0717), "package": est(0.0525, 0.0381, 0.0703)},
                   "final": {"fall": est(0.0975, 0.0778, 0.1202), "package": est(0.0462, 0.0328, 0.0632)}}
    warning = worse_than_old_text(certificate)
    assert warning is not None and "fall 0.0538 → 0.0975" in warning and "package" not in warning
    overlapping = {"old": {"fall": est(0.05, 0.04, 0.07)}, "final": {"fall": est(0.07, 0.06, 0.09)}}
    assert worse_than_old_text(overlapping) is None and worse_than_old_text(None) is None
    exact = {"old": {"any": est(0.1168, 0.1168, 0.1168, "exact")}, "final": {"any": est(0.12, 0.12, 0.12, "exact")}}
    assert "any 0.1168 → 0.12" in worse_than_old_text(exact)
    assert worse_than_old_text({"old": exact["final"], "final": exact["old"]}) is None


def test_type2_stops_after_a_round_that_keeps_no_iterate(tmp_path):
    """[refine] type2_patience: with 1 (the default) Type-2 stops after its first round that
    kept no iterate; with 0 it runs every type2_round. Such a round leaves π_safe as it was, so
    both give π_updated back here (the tiny budget keeps nothing)."""
    import torch

    records, safe = {}, {}
    for patience in (0, 1):
        run = tmp_path / f"patience{patience}"
        run_pipeline(grid_config(refine={"type2_rounds": 2, "type2_patience": patience}), run, progress=False)
        records[patience] = json.loads((run / "phases" / "type2.json").read_text())["rounds"]
        safe[patience] = torch.load(run / "policies" / "safe" / "actor.pt", weights_only=True)
    assert [r["kept_iteration"] for r in records[0]] == [0, 0]
    assert records[1] == records[0][:1]
    updated = torch.load(tmp_path / "patience1" / "policies" / "updated" / "actor.pt", weights_only=True)
    for name, tensor in safe[0].items():
        assert torch.equal(tensor, safe[1][name]) and torch.equal(tensor, updated[name])


def test_the_anchor_of_a_finite_space_is_each_valid_start_once():
    """safe_behaviour with episodes >= the box's points rolls out each valid start once (the last
    batch keeps only the points not yet seen): its (features, actions) are those of one replay of
    all 625 starts, for every agent that violates nothing."""
    import torch

    from marlrefine.builders import env_from
    from marlrefine.refine.type2 import safe_behaviour
    from marlrefine.rl.rollout import ParamStarts, collect_episodes

    policy = load_checkpoint(POLICY)[0]
    cfg = grid_config()
    specs = specs_from(cfg)
    feats, acts = safe_behaviour(env_from(cfg, 64), policy, specs, 1000, seed=0)
    every = env_from(cfg, 1).param_space.enumerate()
    ep = collect_episodes(env_from(cfg, len(every)), policy, ParamStarts(every, order="cycle"),
                          np.random.default_rng(1), deterministic=True, specs=specs)
    safe = np.all([ep.satisfied[s.name].all(axis=1) for s in specs], axis=0)
    T = ep.actions.shape[1]
    mask = ep.active[:, :T] & safe[:, None, :]
    expected = sorted(map(tuple, np.concatenate([ep.features[:, :T][mask], ep.actions[mask][:, None]], axis=1)))
    got = sorted(map(tuple, torch.cat([feats, acts[:, None].to(feats.dtype)], dim=1).numpy()))
    assert len(got) == int(mask.sum()) > 0 and got == expected


@pytest.mark.parametrize("sub_init", ["old", "fresh"])
def test_the_sub_policys_checks_are_recorded_as_its_saved_policy_replays_them(tmp_path, sub_init):
    """[refine] sub_check_every: the Type-1 record keeps how many checked starts π_sub still
    failed at each check. One check per iteration here, so there are as many as it ran, and the
    first that passes is the last; the last is what the saved π_sub fails among the recoverable
    counterexamples, replayed afresh. A copy of π_old keeps walking right for these 3 iterations
    (it fails every start at every check); a fresh policy does not move and passes the first.
    The report's cost table shows them."""
    from marlrefine.builders import env_from
    from marlrefine.records import params_array, read_counterexamples
    from marlrefine.refine.classify import replay

    cfg = grid_config(refine={"sub_check_every": 1, "sub_iterations": 3, "sub_init": sub_init},
                      specs=[{"name": "left", "scope": "local", "formula": "always(col[i] <= 2)"}])
    m = run_pipeline(cfg, tmp_path / "run", progress=False)
    t1 = json.loads((tmp_path / "run" / "phases" / "type1.json").read_text())
    initial = json.loads((tmp_path / "run" / "phases" / "initial.json").read_text())
    checks = t1["sub_checks"]
    recoverable_rows = np.flatnonzero(np.asarray(initial["violated"]) & (np.asarray(initial["first_violation"]) != 0))
    assert checks["every"] == 1 and checks["starts"] == len(recoverable_rows) > 0
    assert len(checks["failing"]) == t1["sub_iterations"] <= 3
    assert all(0 < f <= checks["starts"] for f in checks["failing"][:-1])
    assert t1["sub_iterations"] == 3 or checks["failing"][-1] == 0
    env = env_from(cfg, 16)
    cex = read_counterexamples(tmp_path / "run" / "counterexamples.json")
    params, seeds = params_array([cex[i] for i in recoverable_rows], env.param_space.names)
    sub = load_checkpoint(tmp_path / "run" / "policies" / "sub")[0]
    assert int(replay(env, sub, specs_from(cfg), params, seeds).violated.sum()) == checks["failing"][-1]
    assert checks["failing"] == ([checks["starts"]] * 3 if sub_init == "old" else [0])
    assert m["cost"]["rounds"][0]["phases"]["pi_sub"]["checks"] == checks
    failing = " → ".join(map(str, checks["failing"]))
    assert f"failing at its checks, of {checks['starts']}: {failing})" in (tmp_path / "run" / "report.md").read_text()
