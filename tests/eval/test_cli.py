"""CLI: argument parsing, --set overrides into EvalConfig (nested, typed, with errors), protocol dispatch with a
stubbed policy loader (each protocol gets the force route it should), and the config-asset requirement."""

import pytest

from amc_jax.config import ConfigError
from amc_jax.config import apply_overrides
from amc_jax.eval import cli


def test_overrides():
    e = apply_overrides(cli.EvalConfig(), ["steering.num_clusters=12", "closed_loop.trials=3", "num_steps=4",
                                           "closed_loop.tasks=[plug,vase]"])  # fmt: skip
    assert e.steering.num_clusters == 12 and e.closed_loop.trials == 3 and e.num_steps == 4
    assert e.closed_loop.tasks == ("plug", "vase")
    with pytest.raises(ConfigError):
        apply_overrides(cli.EvalConfig(), ["steering.num_clustrs=3"])


def test_parser():
    a = cli.build_parser().parse_args(["--protocol", "latent", "--checkpoint", "c", "--dataset", "d", "--out", "o",
                                       "--set", "seed=3"])  # fmt: skip
    assert a.protocol == "latent" and a.overrides == ["seed=3"]
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["--protocol", "nope", "--checkpoint", "c", "--dataset", "d", "--out", "o"])


def test_dispatch_force_flags(monkeypatch, tmp_path):
    seen = {}

    class Stop(Exception):
        pass

    def fake_load(checkpoint, dataset, ecfg, *, config_spec=None, use_force=True):
        seen["use_force"] = use_force
        raise Stop

    monkeypatch.setattr(cli, "load_policy", fake_load)
    for proto, want in (("steering", False), ("latent", False), ("force", True), ("closed_loop", True)):
        with pytest.raises(Stop):
            cli.run(proto, "ckpt", "data", str(tmp_path), cli.EvalConfig())
        assert seen["use_force"] is want, proto
    with pytest.raises(ValueError, match="unknown protocol"):
        cli.run("bogus", "ckpt", "data", str(tmp_path), cli.EvalConfig())


def test_config_asset_required():
    with pytest.raises(ValueError, match="--config"):
        cli._train_config({}, None, "data")
