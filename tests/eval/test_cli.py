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
    monkeypatch.setattr(cli, "validate_dataset", lambda dataset: None)  # "data" is a name here, not a dataset
    for proto, want in (("steering", False), ("latent", False), ("force", True), ("closed_loop", True),
                        ("imitation", False)):  # fmt: skip
        with pytest.raises(Stop):
            cli.run(proto, "ckpt", "data", str(tmp_path), cli.EvalConfig())
        assert seen["use_force"] is want, proto
    with pytest.raises(ValueError, match="unknown protocol"):
        cli.run("bogus", "ckpt", "data", str(tmp_path), cli.EvalConfig())


def test_config_asset_required():
    from amc_jax.eval.checkpoint import train_config

    with pytest.raises(ValueError, match="--config"):
        train_config({}, None, "data")


def test_baseline_routes_dispatch(monkeypatch, tmp_path):
    """Steering and closed loop run on a baseline policy; latent and force refuse it, naming z_M and the route."""
    from amc_jax.eval import closed_loop
    from amc_jax.eval import steering
    from amc_jax.eval.policy import InferencePolicy

    class Stub:
        route = "plain"
        require_amc = InferencePolicy.require_amc

    ran = []
    monkeypatch.setattr(cli, "load_policy", lambda *a, **k: (Stub(), None))
    monkeypatch.setattr(cli, "validate_dataset", lambda dataset: None)

    def fake_steering(policy, dataset, out_dir, cfg, meta=None):
        ran.append(("steering", policy.route))
        (out_dir / "steering.md").write_text("table")

    def fake_closed_loop(policy, out_dir, cfg, subtask_source=None, meta=None, **kw):
        ran.append(("closed_loop", policy.route))
        (out_dir / "closed_loop.md").write_text("table")

    monkeypatch.setattr(steering, "run_on_dataset", fake_steering)
    monkeypatch.setattr(closed_loop, "run_closed_loop", fake_closed_loop)
    cli.run("steering", "ckpt", "data", str(tmp_path), cli.EvalConfig())
    cli.run("closed_loop", "ckpt", "data", str(tmp_path), cli.EvalConfig(closed_loop_oracle="expert"))
    assert ran == [("steering", "plain"), ("closed_loop", "plain")]
    for proto in ("latent", "force"):
        with pytest.raises(ValueError, match=r"z_M.*route 'plain'"):
            cli.run(proto, "ckpt", "data", str(tmp_path), cli.EvalConfig())


def test_guidance_override_needs_route_plain(monkeypatch):
    """--set guidance=G on a non-RSS-able checkpoint fails before any model is built."""
    import dataclasses

    from amc_jax.config import load_config
    from amc_jax.data.norm import NormStats
    from amc_jax.eval import checkpoint
    from amc_jax.training import checkpoints
    from tests.eval.conftest import _stats

    cfg = load_config("configs/baseline_forcevla.py:tiny")
    stats = NormStats({"state": _stats(16, -1, 1), "actions": _stats(16, -1, 1)}).to_json()
    monkeypatch.setattr(checkpoints, "load_params", lambda path, step=None: ({}, {"config": {}, "norm_stats": stats}))
    monkeypatch.setattr(checkpoint, "train_config", lambda assets, spec, dataset: cfg)
    with pytest.raises(ValueError, match="guidance"):
        cli.load_policy("ckpt", "data", dataclasses.replace(cli.EvalConfig(), guidance=1.5))


def test_imitation_dispatch(monkeypatch, tmp_path):
    """--protocol imitation samples the training frames of the checkpoint's data config and writes imitation.md."""
    import types

    import numpy as np

    from amc_jax.eval import imitation

    data = types.SimpleNamespace(name="data-config")
    monkeypatch.setattr(cli, "load_policy", lambda *a, **k: ("policy", types.SimpleNamespace(data=data)))
    monkeypatch.setattr(cli, "validate_dataset", lambda dataset: None)
    monkeypatch.setattr(cli, "make_source", lambda cfg, split: ("source", cfg, split))  # cli's own name
    rec = {"frames": np.array([3]), "step_pred_mm": np.array([[2.0, 0.0]]), "step_demo_mm": np.array([[1.0, 0.0]]),
           "rms_mm": np.array([[4.0, 1.0]]), "demo_path_mm": np.array([[50.0, 0.0]]), "noise_corr": 0.05}  # fmt: skip

    def fake_run(policy, source, robot=None, cfg=None):
        assert policy == "policy" and source == ("source", data, "train") and cfg.frames_per_episode == 2
        return {"records": rec, "summary": imitation.summarize(rec)}

    monkeypatch.setattr(imitation, "run_on_source", fake_run)
    ecfg = apply_overrides(cli.EvalConfig(), ["imitation.frames_per_episode=2"])
    res = cli.run("imitation", "ckpt", "data", str(tmp_path), ecfg)
    assert res["summary"]["tcp_rms_mm"] == pytest.approx(np.sqrt(8.5))
    assert "corr(chunk, noise) 0.05" in (tmp_path / "imitation.md").read_text()
    assert (tmp_path / "imitation.json").exists()
