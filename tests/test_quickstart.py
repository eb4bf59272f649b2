"""Quickstart wiring (the full run, minutes of CPU, is measured by hand: see the training room's report).

Checks the stage chain (tiny configs on the generated dataset, each stage initialized from the previous one, one
compile for z_M's final phases) and that the steering hook is skipped with a message when unavailable.
"""

from __future__ import annotations

import builtins
from pathlib import Path

from amc_jax import quickstart


def test_stage_configs_chain(tmp_path):
    data = tmp_path / "data"
    prev = None
    for stage in quickstart.STAGES:
        cfg = quickstart._stage_config(stage, data, prev, None)
        assert cfg.stage == stage and cfg.model_variant == "tiny"
        assert cfg.data.dataset == str(data) and not cfg.data.fake
        assert cfg.init_from == (None if prev is None else str(prev))
        assert cfg.data.vision == (stage not in ("zt", "b1"))  # B1 trains on the wrench alone
        assert cfg.xla_opt_level == 0
        # z_T supervises the labeled arms; every later stage trains all channels and steps, padding included
        assert cfg.data.flow_mask == ("labeled_arms" if stage == "zt" else "all")
        assert cfg.data.mask_padded_steps == (stage == "zt")
        prev = tmp_path / stage
    zm = quickstart._stage_config("zm", data, None, None)
    assert zm.cf_from_frac == zm.stabilize_from_frac == 0.8
    assert (zm.num_steps, zm.ema_decay) == (2400, 0.99)  # quickstart.ZM_DEFAULTS, on top of the tiny config
    assert quickstart._stage_config("zt", data, None, None).num_steps == 800  # quickstart.ZT_DEFAULTS
    total = sum(quickstart._stage_config(s, data, None, None).num_steps for s in quickstart.STAGES)
    # about 3,400 updates in all, 2400 of them z_M's, 800 z_T's (the 15-minute budget)
    assert 1000 <= total <= 3400
    assert quickstart._stage_config("zt", data, None, 50).num_steps == 50
    assert (
        quickstart._stage_config("zt", data, None, None, quickstart.split_sets(["zt.num_steps=300"])).num_steps == 300
    )
    # --steps and the user's --set win over the quickstart's own z_M settings
    assert quickstart._stage_config("zm", data, None, 50).num_steps == 50
    sets = quickstart.split_sets(["zm.num_steps=800", "zm.ema_decay=null"])
    zm800 = quickstart._stage_config("zm", data, None, None, sets)
    assert (zm800.num_steps, zm800.ema_decay) == (800, None)


def test_eval_hook_skips_when_missing(tmp_path, monkeypatch, capsys):
    real_import = builtins.__import__

    def fake_import(name, *args, **kw):
        if name == "amc_jax.eval.steering":
            raise ImportError("not built yet")
        return real_import(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    quickstart._evaluate(tmp_path, tmp_path / "data")
    assert "steering evaluation skipped" in capsys.readouterr().out


def test_logged_losses_first_and_last(tmp_path):
    assert quickstart._logged_losses(tmp_path) is None  # no metrics.jsonl yet
    lines = [
        '{"step": 20, "loss": 0.5}',
        '{"step": 10, "loss": 0.9}',
        '{"step": 30, "lr": 0.1}',
        '{"step": 40, "loss": 0.7}',
    ]
    (tmp_path / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    assert quickstart._logged_losses(tmp_path) == (0.9, 0.7)  # sorted by step; records without a loss skipped


def test_stage_sets_go_to_their_stage(tmp_path):
    split = quickstart.split_sets(["zt.batch_size=32", "peak_lr=2e-3", "zm.data.prompt_source=label"])
    assert split["zt"] == ["batch_size=32", "peak_lr=2e-3"]
    assert split["zm"] == ["peak_lr=2e-3", "data.prompt_source=label"]  # a dotted key that is not a stage name
    assert split["b1"] == split["b2"] == ["peak_lr=2e-3"]
    data = tmp_path / "data"
    assert quickstart._stage_config("zt", data, None, None, split).batch_size == 32
    assert quickstart._stage_config("zm", data, None, None, split).batch_size == 8  # the tiny config's, untouched
    assert quickstart._stage_config("b2", data, None, None, split).peak_lr == 2e-3


def test_oracle_vs_policy_line_counts_the_same_interventions(tmp_path, capsys):
    import numpy as np

    from amc_jax.eval import records as R
    from tests.eval.test_report import _steering

    rng = np.random.default_rng(3)
    oracle, policy = _steering(rng, 0.9), _steering(rng, 0.3)
    R.write_records(tmp_path / "o", "steering", {"counts": {}}, oracle)
    R.write_records(tmp_path / "p", "steering", {"counts": {}}, policy)
    quickstart._oracle_vs_policy(tmp_path / "o", tmp_path / "p")
    out = capsys.readouterr().out.splitlines()
    single = [r for r in oracle if not r["dual"]]
    ko = sum(r["vs_empty"] for r in single)
    kp = sum(r["vs_empty"] for r in policy if not r["dual"])
    assert f"single, same interventions: Vs. Empty {ko} vs {kp} of {len(single)}" in out[0]
    assert out[1].startswith("[quickstart] oracle vs policy coordinate, dual") and "pair separation" in out[1]


def test_inference_policy_follows_the_stage_config(tmp_path):
    """The quickstart's imitation, closed-loop and steering policies decode with the training config's data
    conventions (a policy built with the default delta mode refused an absolute-target run's imitation check)."""
    import numpy as np

    from amc_jax.data import NormStats
    from amc_jax.data.norm import KeyStats

    def stats(d, lo, hi):
        return KeyStats(q01=np.full(d, lo), q99=np.full(d, hi), mean=np.zeros(d), std=np.ones(d))

    path = tmp_path / "abs.json"
    NormStats({"state": stats(16, -1.5, 1.5), "actions": stats(16, -1.5, 1.5), "wrench": stats(6, -20, 20)}).save(path)
    sets = quickstart.split_sets(["data.action_mode=absolute", f"data.norm_stats={path}"])
    cfg = quickstart._stage_config("zm", tmp_path / "data", None, None, sets)
    params = quickstart._start_params(cfg, None)
    assert quickstart._inference_policy(cfg, params).cfg.action_mode == "absolute"
    assert quickstart._inference_policy(cfg, params, use_force=False).cfg.use_force is False


def test_episode_counts_reach_the_generator(tmp_path, monkeypatch):
    """--atomic-episodes / --task-episodes are passed to `quickstart_dataset`; the held-out episodes do not move."""
    import pytest

    from amc_jax.sim import generate

    seen = {}

    def fake_dataset(out, **kw):
        seen.update(kw)
        raise SystemExit(0)  # stop before labels and training

    monkeypatch.setattr(quickstart, "quickstart_dataset", fake_dataset)
    with pytest.raises(SystemExit):
        quickstart.main(["--workdir", str(tmp_path), "--task-episodes", "12", "--atomic-episodes", "24"])
    assert (seen["task_episodes"], seen["atomic_episodes"]) == (12, 24)
    with pytest.raises(SystemExit) as e:
        quickstart.main(["--workdir", str(tmp_path), "--task-episodes", "0"])
    assert e.value.code == 2

    def heldout(n_task):
        fams = ("atomic", "fruit")
        jobs = generate.make_jobs(fams, {"atomic": 2, "fruit": n_task}, {f: 1 for f in fams}, seed=0,
                                  image_size=(16, 16), render=False, heldout_episodes={f: 1 for f in fams})  # fmt: skip
        return [(j.family, j.seed(0)) for j in jobs if j.split == "heldout"]

    assert heldout(6) == heldout(12)  # more training episodes, the same held-out layouts

    with pytest.raises(SystemExit):
        quickstart.main(["--workdir", str(tmp_path), "--heldout-task-episodes", "4"])
    assert seen["heldout_task_episodes"] == 4
    with pytest.raises(SystemExit) as e:
        quickstart.main(["--workdir", str(tmp_path), "--heldout-task-episodes", "0"])
    assert e.value.code == 2

    # through quickstart_dataset: more held-out task episodes add layouts and change none of the others
    jobs = {}

    def fake_generate(out, job_list, **kw):
        jobs[len(jobs)] = [(j.family, j.split, j.seed(0)) for j in job_list]

    monkeypatch.setattr(generate, "generate", fake_generate)
    generate.quickstart_dataset(tmp_path / "d1")
    generate.quickstart_dataset(tmp_path / "d3", heldout_task_episodes=3)
    one, three = jobs[0], jobs[1]
    assert set(one) < set(three)
    added = [j for j in three if j not in one]
    assert added and all(split == "heldout" and fam != "atomic" for fam, split, _ in added)
    assert len(added) == 2 * len({fam for fam, _, _ in added})  # two more per task family


def test_small_variant_keeps_its_tier_configs(tmp_path):
    data = tmp_path / "data"
    for stage in quickstart.STAGES:
        small = quickstart._stage_config(stage, data, None, None, variant="small")
        assert small.model_variant == "small" and small.data.image_size == (112, 112)
        assert small.xla_opt_level is None  # compiled as usual, not the tiny CPU model's fast-compiling level
    zt, zm = (quickstart._stage_config(s, data, None, None, variant="small") for s in ("zt", "zm"))
    # the small tier's counts (configs/common.py), not the tiny quickstart's 800 / 2400; the quickstart's z_M EMA
    assert (zt.num_steps, zm.num_steps, zm.ema_decay, zm.batch_size) == (3000, 3000, 0.99, 32)
    assert zm.cf_from_frac == zm.stabilize_from_frac == 0.8


def test_cli_rejects_an_unknown_variant_and_stage(capsys):
    import pytest

    for argv in (["--variant", "huge"], ["--last-stage", "z9"]):
        with pytest.raises(SystemExit) as e:
            quickstart.main(argv)
        assert e.value.code == 2 and "invalid choice" in capsys.readouterr().err


def test_allow_config_change_reaches_train(tmp_path, monkeypatch):
    """The resume check's own advice ("pass --allow-config-change") works on the quickstart: the flag reaches
    `train`, and without it `train` is told to refuse a changed config or dataset."""
    import pytest

    for name in ("_dataset", "_labels", "_norm_stats"):
        monkeypatch.setattr(quickstart, name, lambda *a, **k: None)
    monkeypatch.setattr(quickstart, "_start_params", lambda cfg, prev: None)
    seen = []

    def fake_train(cfg, workdir, *, allow_config_change=False):
        seen.append((Path(workdir).name, allow_config_change))
        raise SystemExit(0)

    monkeypatch.setattr(quickstart, "train", fake_train)
    for flag, want in (([], False), (["--allow-config-change"], True)):
        with pytest.raises(SystemExit):
            quickstart.main(["--workdir", str(tmp_path), "--no-eval", *flag])
        assert seen.pop() == ("zt", want)
