"""Export a policy's deterministic actor to ONNX: observations (B, M, O) in, actions out.

The graph holds everything between an env's observations and the action it is sent: the agent-id
one-hot the actor reads (where the architecture has it), the MLP and the deterministic head
(argmax for Discrete actions, int64 (B, M); the squashed or clipped Gaussian mean for Box
actions, float32 (B, M, A)). marlrefine policies have no observation normaliser; an imported one
keeps none either. ``onnx`` and ``onnxruntime`` are the ``onnx`` extra.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import nn

from marlrefine.errors import RunDirError
from marlrefine.rl.checkpoint import load_checkpoint
from marlrefine.rl.networks import Policy


class DeterministicActor(nn.Module):
    """``policy``'s deterministic action for observations (B, M, O), as ``Policy.act(deterministic=True)``."""

    def __init__(self, policy: Policy):
        super().__init__()
        self.policy = policy
        self.agent_ids: torch.Tensor
        self.register_buffer("agent_ids", torch.eye(policy.arch.n_agents))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs
        if self.policy.arch.agent_id:
            x = torch.cat([obs, self.agent_ids.unsqueeze(0).expand(obs.shape[0], -1, -1)], dim=-1)
        out = self.policy._head(x)
        if self.policy.arch.action.kind == "discrete":
            return out.argmax(-1)
        return self.policy._squash(out)


def export_onnx(policy_dir: str | Path, out: str | Path) -> Path:
    """Write ``policy_dir``'s deterministic actor to the ONNX file ``out`` (input ``obs``, output ``actions``,
    dynamic batch)."""
    out = Path(out)
    if out.exists() and out.is_dir():
        raise RunDirError(f"--out '{out}' is a directory; pass a file path such as policy.onnx")
    policy, _, _ = load_checkpoint(policy_dir)
    actor = DeterministicActor(policy).eval()
    example = torch.zeros(1, policy.arch.n_agents, policy.arch.obs_dim)
    out.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings(), torch.no_grad():  # the TorchScript-based exporter is deprecated, and exact here
        warnings.simplefilter("ignore")
        torch.onnx.export(actor, (example,), str(out), input_names=["obs"], output_names=["actions"],
                          dynamic_axes={"obs": {0: "batch"}, "actions": {0: "batch"}}, dynamo=False)
    return out


__all__ = ["DeterministicActor", "export_onnx"]
