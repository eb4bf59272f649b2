"""Multi-host settings: hand-launch coordinates are validated together and reach jax.distributed.initialize."""

import dataclasses

import pytest

from amc_jax import train as train_mod
from amc_jax.training.train_config import TrainConfig


def test_hand_launch_fields_validated_together():
    TrainConfig(distributed=True)  # cluster environment: nothing to give
    ok = TrainConfig(distributed=True, coordinator_address="10.0.0.1:1234", num_processes=2, process_id=1)
    assert ok.process_id == 1
    with pytest.raises(ValueError, match=r"missing \['process_id'\]"):
        TrainConfig(distributed=True, coordinator_address="10.0.0.1:1234", num_processes=2)
    with pytest.raises(ValueError, match="also set distributed=true"):
        TrainConfig(num_processes=2)
    with pytest.raises(ValueError, match=r"process_id must be in \[0, num_processes\)"):
        TrainConfig(distributed=True, coordinator_address="h:1", num_processes=2, process_id=2)


def test_initialize_distributed_passes_coordinates(monkeypatch):
    calls = []
    monkeypatch.setattr(train_mod.jax.distributed, "initialize", lambda **kw: calls.append(kw))
    base = TrainConfig(distributed=True)
    train_mod.initialize_distributed(base)
    train_mod.initialize_distributed(
        dataclasses.replace(base, coordinator_address="h:9", num_processes=4, process_id=3)
    )
    assert calls == [{}, {"coordinator_address": "h:9", "num_processes": 4, "process_id": 3}]


def test_cli_override_reaches_the_config():
    from amc_jax.config import load_config

    cfg = load_config(
        "configs/zm.py:tiny",
        ["distributed=true", "coordinator_address=h:9", "num_processes=2", "process_id=0"],
    )
    assert (cfg.distributed, cfg.coordinator_address, cfg.num_processes, cfg.process_id) == (True, "h:9", 2, 0)
