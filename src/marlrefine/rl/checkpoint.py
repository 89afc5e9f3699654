"""Checkpoints: a directory with ``actor.pt``, ``critic.pt`` (state_dicts,
loaded with ``torch.load(weights_only=True)``) and ``meta.json`` (env id and
options, architecture, training config, steps, mean return, version)."""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch

from marlrefine import __version__
from marlrefine.errors import CheckpointError
from marlrefine.rl.networks import Architecture, Critic, Policy
from marlrefine.rundir import write_atomic, write_json

FILES = ("actor.pt", "critic.pt", "meta.json")


def save_checkpoint(directory: str | os.PathLike, policy: Policy, critic: Critic, meta: dict[str, Any]) -> Path:
    """Write the checkpoint atomically enough: files are replaced, never half-written."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    full = {"format": "marlrefine-checkpoint/1", "version": __version__, **meta,
            "architecture": policy.arch.to_dict()}
    for name, obj in (("actor.pt", policy.state_dict()), ("critic.pt", critic.state_dict())):
        write_atomic(d / name, functools.partial(_save_state, obj))
    write_json(d / "meta.json", full, sort_keys=True)
    return d


def _save_state(state: dict[str, Any], path: str | os.PathLike) -> None:
    """``torch.save``, whose write failures (a full disk) are RuntimeErrors, as one line."""
    try:
        torch.save(state, path)
    except (RuntimeError, OSError) as e:
        raise CheckpointError(f"cannot write the checkpoint file '{path}' ({str(e).splitlines()[0][:120]}); the disk "
                              "may be full: free space, then rerun the same command to resume") from None


def read_meta(directory: str | os.PathLike) -> dict[str, Any]:
    d = Path(directory)
    if not d.is_dir():
        raise CheckpointError(f"no checkpoint directory at '{d}'; train one with `marlrefine train CONFIG --out {d}`")
    missing = [f for f in FILES if not (d / f).is_file()]
    if missing:
        raise CheckpointError(f"checkpoint '{d}' lacks {', '.join(missing)}; it needs {', '.join(FILES)}")
    try:
        meta = json.loads((d / "meta.json").read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"checkpoint '{d}': meta.json is not valid JSON ({e})") from None
    if "architecture" not in meta or "env" not in meta:
        raise CheckpointError(f"checkpoint '{d}': meta.json lacks 'architecture' or 'env'; was it written by marlrefine?")
    return meta


def _load_state(module: torch.nn.Module, path: Path) -> None:
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # corrupted or not a state_dict
        raise CheckpointError(f"cannot read '{path}' as a weights-only state_dict ({type(e).__name__})") from None
    try:
        module.load_state_dict(state)
    except RuntimeError as e:
        first = str(e).strip().splitlines()
        detail = first[1].strip() if len(first) > 1 else first[0]
        raise CheckpointError(f"'{path}' does not match the architecture in meta.json: {detail}") from None


def load_checkpoint(directory: str | os.PathLike, expect: Architecture | None = None) -> tuple[Policy, Critic, dict]:
    """Policy, critic and meta from a checkpoint; ``expect`` checks it fits an env."""
    d = Path(directory)
    meta = read_meta(d)
    try:
        arch = Architecture.from_dict(meta["architecture"])
    except (KeyError, TypeError) as e:
        raise CheckpointError(f"checkpoint '{d}': bad architecture in meta.json ({e})") from None
    if expect is not None:
        for key in ("obs_dim", "state_dim", "n_agents", "action"):
            if getattr(arch, key) != getattr(expect, key):
                raise CheckpointError(f"checkpoint '{d}' has {key} = {getattr(arch, key)} but the env needs "
                                      f"{getattr(expect, key)}; train a policy for this env")
    policy, critic = Policy(arch), Critic(arch)
    _load_state(policy, d / "actor.pt")
    _load_state(critic, d / "critic.pt")
    policy.eval()
    critic.eval()
    return policy, critic, meta


def policy_fingerprint(policy: Policy) -> str:
    """A short hash of the actor's weights (ties a falsification store or a run to its π_old)."""
    h = hashlib.sha256()
    for k, v in sorted(policy.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().numpy().tobytes())
    return h.hexdigest()[:16]
