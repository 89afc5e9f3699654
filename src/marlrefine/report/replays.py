"""GIF replays of counterexamples before and after refinement, side by side (paper Fig. 3 e-h).

An episode is rolled out once with the policy (deterministic, exact params and seed), and its
actions are replayed on a copy of the env that renders; envs are deterministic given the seed,
so the rendered trajectory is the one that was evaluated.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from marlrefine.envs.base import VecEnv
from marlrefine.rl.networks import Policy
from marlrefine.rl.rollout import ParamStarts, collect_episodes


def can_render(env: VecEnv) -> bool:
    return callable(getattr(env, "render_frame", None))


def episode_frames(env: VecEnv, policy: Policy, params: np.ndarray, seed: int, every: int = 2) -> list[np.ndarray]:
    """Frames of one deterministic episode of ``policy`` from ``params`` (every ``every``-th step)."""
    if env.num_envs != 1:
        raise ValueError("episode_frames renders one copy; build the env with num_envs=1")
    params = np.asarray(params, dtype=np.float64).reshape(1, -1)
    ep = collect_episodes(env, policy, ParamStarts(params, np.array([seed]), order="cycle"),
                          np.random.default_rng(0), None, deterministic=True)
    actions = ep.actions[0, :int(ep.lengths[0])]
    env.reset(seed=[int(seed)], params=params)
    frames = [env.render_frame(0)]
    for t, a in enumerate(actions):
        env.step(a[None])
        if (t + 1) % every == 0 or t + 1 == len(actions):
            frames.append(env.render_frame(0))
    return frames


def side_by_side(left: list[np.ndarray], right: list[np.ndarray], gap: int = 8) -> list[np.ndarray]:
    """Join two frame lists horizontally; the shorter one holds its last frame."""
    n = max(len(left), len(right))
    h = max(left[0].shape[0], right[0].shape[0])

    def pad(f):
        out = np.full((h, f.shape[1], 3), 255, np.uint8)
        out[:f.shape[0]] = f[..., :3]
        return out

    sep = np.full((h, gap, 3), 255, np.uint8)
    return [np.concatenate([pad(left[min(k, len(left) - 1)]), sep, pad(right[min(k, len(right) - 1)])], axis=1)
            for k in range(n)]


def write_gif(path: str | Path, frames: list[np.ndarray], fps: float = 15.0, max_width: int = 960) -> Path:
    """Write an animated GIF, halving the resolution until it is at most ``max_width`` wide."""
    import imageio.v2 as imageio

    while frames and frames[0].shape[1] > max_width:
        frames = [f[::2, ::2] for f in frames]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
    return path


def pick_counterexample(cex: list[dict], spec: str) -> dict | None:
    """The spec's counterexample to show: a corrected one if any, else a recoverable one, else the first."""
    mine = [c for c in cex if c["spec"] == spec]
    for want in (lambda c: c.get("class") in ("type1", "type2"), lambda c: c.get("class") != "irrecoverable",
                 lambda c: True):
        for c in mine:
            if want(c):
                return c
    return None
