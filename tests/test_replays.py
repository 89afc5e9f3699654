"""GIF replays: the rendered episode is the evaluated one, frames join side by side, the GIF is written."""

import numpy as np

from marlrefine.config import load_config
from marlrefine.envs import make_env
from marlrefine.experiment import architecture_for, new_networks
from marlrefine.report.replays import episode_frames, pick_counterexample, side_by_side, write_gif


def test_episode_frames_side_by_side_and_gif(tmp_path):
    cfg = load_config("configs/cacc.toml")
    env = make_env("cacc", 1, horizon=12, render_mode="rgb_array")
    policy, _ = new_networks(architecture_for(env, cfg), 0)
    p = np.array([2.0, 1.0, 0.5, -0.5])
    a = episode_frames(env, policy, p, 3, every=4)
    assert len(a) == 1 + 3 and a[0].ndim == 3 and a[0].dtype == np.uint8
    # the env is left at the end of the rendered episode: the same state a plain rollout reaches
    ref = make_env("cacc", 1, horizon=12)
    from marlrefine.rl.rollout import ParamStarts, collect_episodes
    ep = collect_episodes(ref, policy, ParamStarts(p[None], np.array([3]), order="cycle"), np.random.default_rng(0),
                          None, deterministic=True)
    assert np.array_equal(env.signals()["speed"], ref.signals()["speed"]) and ep.lengths[0] == 12
    b = a[:2]
    joined = side_by_side(a, b)
    assert len(joined) == 4 and joined[0].shape == (a[0].shape[0], 2 * a[0].shape[1] + 8, 3)
    assert np.array_equal(joined[3][:, -b[0].shape[1]:], b[-1])  # the shorter side holds its last frame
    gif = write_gif(tmp_path / "r.gif", joined, max_width=400)
    import imageio.v2 as imageio
    frames = imageio.mimread(gif)
    assert len(frames) == 4 and frames[0].shape[1] <= 400


def test_pick_counterexample_prefers_a_corrected_one():
    cex = [{"spec": "s", "class": "irrecoverable"}, {"spec": "s", "class": "uncorrected"},
           {"spec": "s", "class": "type2"}, {"spec": "t", "class": "type1"}]
    assert pick_counterexample(cex, "s")["class"] == "type2"
    assert pick_counterexample(cex[:2], "s")["class"] == "uncorrected"
    assert pick_counterexample(cex, "u") is None


def test_replays_add_the_loops_unresolved_counterexamples(tmp_path):
    import dataclasses

    from marlrefine.phases import render_replays
    from marlrefine.records import Counterexample

    cfg = load_config("configs/cacc.toml")
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, options={**cfg.env.options, "horizon": 12}))
    env = make_env("cacc", 1, horizon=12)
    policy, _ = new_networks(architecture_for(env, cfg), 0)
    names = env.param_space.names
    found = Counterexample("collision", dict(zip(names, [2.0, 1.0, 0.5, -0.5], strict=True)), 3, -1.0, [-1.0], 5,
                           [[0, 1]], "bo", 0, "type1", "type1", False, False)
    stuck = dataclasses.replace(found, params=dict(zip(names, [4.9, 2.0, 0.9, 0.0], strict=True)), seed=4,
                                cls="uncorrected", corrected_by=None)
    out = render_replays(cfg, tmp_path, policy, policy, [found], unresolved=[stuck, stuck, stuck, stuck])
    assert [r["path"] for r in out] == ["figures/replay_collision.gif", "figures/unresolved_0.gif",
                                        "figures/unresolved_1.gif", "figures/unresolved_2.gif"]  # at most 3
    assert [r.get("unresolved", False) for r in out] == [False, True, True, True]
    assert out[1]["params"] == stuck.params and out[1]["seed"] == 4
    assert all((tmp_path / r["path"]).stat().st_size > 0 for r in out)
