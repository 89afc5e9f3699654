"""TensorBoard (the extra installed): train and refinement phases write their scalars beside the CSV logs."""

import dataclasses

import pytest

from marlrefine.config import load_config
from marlrefine.experiment import train_policy
from marlrefine.rl.mappo import read_log

pytest.importorskip("tensorboard")


def scalars(directory):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(directory))
    acc.Reload()
    return {tag: [e.value for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_training_writes_return_losses_and_violation_rates(tmp_path):
    cfg = load_config("configs/gridworld.toml")
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, iterations=3, num_envs=32))
    train_policy(cfg, tmp_path / "pol", progress=False)
    got = scalars(tmp_path / "pol" / "tb" / "train_log")
    log = read_log(tmp_path / "pol" / "train_log.csv")
    assert got["mean_return"] == pytest.approx([row["mean_return"] for row in log], abs=1e-5)
    assert {"policy_loss", "value_loss", "success_rate", "violation_rate/flame", "violation_rate/collision"} <= set(got)
    assert all(0 <= v <= 1 for v in got["violation_rate/flame"]) and len(got["violation_rate/flame"]) == 3
