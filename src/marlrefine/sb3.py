"""Import a Stable-Baselines3 PPO ``MlpPolicy`` as a marlrefine checkpoint (no unpickling).

The policy trained on the config's env through SuperSuit's parameter-sharing wrappers (one
network for every agent, the agent's own observation in, no agent id). The weights come from
the zip's ``policy.pth``, read with ``torch.load(weights_only=True)``; the architecture is
inferred from the state dict's shapes and the config's spaces. The actor is
``mlp_extractor.policy_net`` + ``action_net`` (+ ``log_std`` for Box actions: a Gaussian clipped
to the bounds, as SB3 acts); the critic is ``mlp_extractor.value_net`` + ``value_net``, a local
critic. The activation is not in the weights: the JSON ``data`` entry names it where
``policy_kwargs`` set one, SB3's default (tanh) otherwise. Anything else (a CNN or another
features extractor, gSDE, policy and value nets of different widths) is refused in one line.
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from pathlib import Path

import numpy as np
import torch

from marlrefine.config import Config
from marlrefine.errors import ConfigError
from marlrefine.rl.checkpoint import save_checkpoint
from marlrefine.rl.networks import ActionSpec, Architecture, Critic, Policy

_KNOWN = re.compile(r"^(mlp_extractor\.(policy_net|value_net)\.\d+\.(weight|bias)|action_net\.(weight|bias)|"
                    r"value_net\.(weight|bias)|log_std)$")


class SB3ImportError(ConfigError):
    """The SB3 model cannot be imported (the message says what is unsupported)."""


def _read(model: Path) -> tuple[dict[str, torch.Tensor], dict]:
    if not model.is_file():
        raise SB3ImportError(f"no SB3 model at '{model}'; pass the .zip that model.save() wrote")
    try:
        with zipfile.ZipFile(model) as z:
            names = set(z.namelist())
            if "policy.pth" not in names:
                raise SB3ImportError(f"'{model}' has no policy.pth; is it a Stable-Baselines3 model.save() zip?")
            raw_state, raw_data = z.read("policy.pth"), (z.read("data") if "data" in names else b"{}")
    except zipfile.BadZipFile:
        raise SB3ImportError(f"'{model}' is not a zip file; pass the .zip that model.save() wrote") from None
    try:  # weights only: a pickle of anything else is refused, never run
        state = torch.load(io.BytesIO(raw_state), weights_only=True, map_location="cpu")
    except Exception as e:  # noqa: BLE001 - torch raises RuntimeError, UnpicklingError, EOFError, ... here
        raise SB3ImportError(f"'{model}': its policy.pth is not a weights-only torch state dict "
                             f"({type(e).__name__}); pass the .zip that model.save() wrote") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise SB3ImportError(f"'{model}': its policy.pth holds no state dict of tensors; pass the .zip that "
                             f"model.save() wrote")
    try:
        data = json.loads(raw_data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise SB3ImportError(f"'{model}': its 'data' entry is not JSON; pass the .zip that model.save() wrote") from None
    if not isinstance(data, dict):
        raise SB3ImportError(f"'{model}': its 'data' entry is a JSON {type(data).__name__}, not an object; pass the "
                             f".zip that model.save() wrote")
    return state, data


def _layers(state: dict, prefix: str) -> list[tuple[torch.Tensor, torch.Tensor]]:
    idx = sorted({int(k.split(".")[2]) for k in state if k.startswith(prefix + ".")})
    return [(state[f"{prefix}.{i}.weight"], state[f"{prefix}.{i}.bias"]) for i in idx]


def _activation(data: dict) -> str:
    """The activation named in the model's JSON ``policy_kwargs`` (never unpickled); SB3's default tanh."""
    text = json.dumps(data.get("policy_kwargs", {}))
    if "activation_fn" not in text:
        return "tanh"
    for name, ours in (("ReLU", "relu"), ("Tanh", "tanh")):
        if re.search(rf"activation\.{name}\b|\b{name}'", text):
            return ours
    raise SB3ImportError("the model's activation_fn is neither ReLU nor Tanh; only those two are supported")


def architecture_from_sb3(state: dict, data: dict, cfg: Config) -> Architecture:
    """The marlrefine architecture of an SB3 MlpPolicy state dict on the config's env."""
    unknown = sorted(k for k in state if not _KNOWN.match(k))
    if unknown:
        raise SB3ImportError(f"unsupported SB3 policy: '{unknown[0]}' (only MlpPolicy with a flatten extractor is "
                           f"supported, no CNN, shared or custom extractor)")
    pi, vf = _layers(state, "mlp_extractor.policy_net"), _layers(state, "mlp_extractor.value_net")
    hidden = tuple(int(w.shape[0]) for w, _ in pi)
    if not hidden:
        raise SB3ImportError("unsupported SB3 policy: no hidden layers in mlp_extractor.policy_net (net_arch=[])")
    if tuple(int(w.shape[0]) for w, _ in vf) != hidden:
        raise SB3ImportError(f"unsupported SB3 policy: the value net's widths {[int(w.shape[0]) for w, _ in vf]} differ "
                           f"from the policy net's {list(hidden)}; train with the same net_arch for pi and vf")
    env = cfg.probe_env
    obs_dim = int(np.prod(env.observation_space.shape or ()))
    if int(pi[0][0].shape[1]) != obs_dim:
        raise SB3ImportError(f"the SB3 policy takes {int(pi[0][0].shape[1])} inputs but {cfg.env.id}'s agents observe "
                           f"{obs_dim}; train it on this config's env (marlrefine.envs.as_parallel_env)")
    action = ActionSpec.from_space(env.action_space)
    if int(state["action_net.weight"].shape[0]) != action.dim:
        raise SB3ImportError(f"the SB3 policy has {int(state['action_net.weight'].shape[0])} action outputs, "
                           f"{cfg.env.id} needs {action.dim}")
    if action.kind == "box" and ("log_std" not in state or tuple(state["log_std"].shape) != (action.dim,)):
        raise SB3ImportError("unsupported SB3 policy: a Box action without a state-independent log_std "
                           "(gSDE or squashed policies are not supported)")
    return Architecture(obs_dim=obs_dim, state_dim=env.state_dim, n_agents=env.n_agents, action=action,
                        hidden=hidden, activation=_activation(data), agent_id=False, critic="local",
                        log_std_init=float(state["log_std"].mean()) if action.kind == "box" else -0.5,
                        action_squash="clip" if action.kind == "box" else "tanh")


def _copy_mlp(body: torch.nn.Sequential, layers: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
    linears = [m for m in body if isinstance(m, torch.nn.Linear)]
    for lin, (w, b) in zip(linears, layers, strict=True):
        lin.weight.copy_(w)
        lin.bias.copy_(b)


@torch.no_grad()
def import_sb3(model: str | Path, cfg: Config, out: str | Path, command: str | None = None) -> Path:
    """Write a marlrefine checkpoint at ``out`` from the SB3 PPO model zip ``model``."""
    model = Path(model)
    state, data = _read(model)
    arch = architecture_from_sb3(state, data, cfg)
    policy, critic = Policy(arch), Critic(arch)
    _copy_mlp(policy.body, _layers(state, "mlp_extractor.policy_net") + [(state["action_net.weight"],
                                                                          state["action_net.bias"])])
    _copy_mlp(critic.body, _layers(state, "mlp_extractor.value_net") + [(state["value_net.weight"],
                                                                         state["value_net.bias"])])
    if arch.action.kind == "box":
        policy.log_std.copy_(state["log_std"])
    # the critic was trained on raw returns: the value normaliser starts as the identity and learns on
    policy.eval()
    critic.eval()
    meta = {"env": {"id": cfg.env.id, "options": cfg.env.options}, "config": cfg.to_dict(),
            "command": command or f"marlrefine import sb3 {model} --config {cfg.source or 'CONFIG'} --out {out}",
            "imported_from": {"format": "stable-baselines3", "model": str(model),
                              "num_timesteps": data.get("num_timesteps")},
            "steps": int(data.get("num_timesteps") or 0)}
    return save_checkpoint(out, policy, critic, meta)


__all__ = ["SB3ImportError", "architecture_from_sb3", "import_sb3"]
