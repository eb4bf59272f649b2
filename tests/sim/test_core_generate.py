"""Recording and generation: frame layout of a recorded episode, determinism by seed (and across worker counts),
the CLI, the contact-sheet preview, and OOD layouts never appearing in the train split of any family."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from amc_jax.lerobot import LeRobotDataset
from amc_jax.sim import scene as sc
from amc_jax.sim.env import SimEnv
from amc_jax.sim.generate import generate
from amc_jax.sim.generate import main
from amc_jax.sim.generate import make_jobs
from amc_jax.sim.preview import preview_dataset
from amc_jax.sim.recorder import record_episode
from amc_jax.sim.tasks import available_families
from amc_jax.sim.tasks import make_task

SIZE = (24, 32)


def test_record_episode_frame_layout():
    ep, summary = record_episode("atomic", 5, "train", image_size=SIZE)
    n = ep.length
    assert summary["frames"] == n and summary["success"] and summary["family"] == "atomic"
    f = ep.frames
    assert f["observation.state"].shape == (n, 16) and f["observation.state"].dtype == np.float32
    assert f["action"].shape == (n, 32) and np.all(f["action"][:, 16:] == 0)
    assert f["observation.wrench"].shape == (n, 4, 2, 6)
    for cam in sc.CAMERAS:
        assert f[f"observation.images.{cam}"].shape == (n, *SIZE, 3)
    env = SimEnv.make("atomic", 5, "train", SIZE)
    obs = env.observe()
    np.testing.assert_array_equal(f["observation.state"][0], obs["state"].astype(np.float32))
    np.testing.assert_array_equal(f["observation.images.base"][0], obs["images"]["base"])
    # frame t's action is what the expert commanded from o_t, and o_{t+1} is the result of executing it
    _, a0 = next(iter(env.task.expert(env, env.layout, env.rng_expert)))
    np.testing.assert_allclose(f["action"][0, :16], a0, atol=1e-6)
    obs1 = env.step_action(a0)
    np.testing.assert_array_equal(f["observation.state"][1], obs1["state"].astype(np.float32))
    np.testing.assert_array_equal(f["observation.wrench"][1], obs1["wrench"].astype(np.float32))
    assert set(ep.subtasks) == {env.layout.params["prompt"]} and ep.task == "perform the atomic motion"
    env.close()


def _jobs(seed=0, render=True, n_train=2):
    return make_jobs(["atomic"], {"atomic": n_train}, {"atomic": 1}, seed=seed, image_size=SIZE, render=render)


def _same_dataset(a: LeRobotDataset, b: LeRobotDataset):
    assert a.num_frames == b.num_frames and a.num_episodes == b.num_episodes
    for key in ("observation.state", "action", "observation.wrench", "subtask_index"):
        np.testing.assert_array_equal(a.column(key), b.column(key))
    idx = np.arange(0, a.num_frames, 7)
    for cam in a.camera_keys:
        np.testing.assert_array_equal(a.images(cam, idx), b.images(cam, idx))
    assert [a.episode_meta(e)["layout"] for e in range(a.num_episodes)] == [
        b.episode_meta(e)["layout"] for e in range(b.num_episodes)
    ]


@pytest.mark.slow
def test_generate_is_deterministic_and_readable(tmp_path):
    r1 = generate(tmp_path / "a", _jobs(n_train=1), image_mode="png", progress_bar=False)
    generate(tmp_path / "b", _jobs(n_train=1), image_mode="png", progress_bar=False)
    generate(tmp_path / "c", _jobs(seed=1, render=False, n_train=1), progress_bar=False)
    a, b, c = (LeRobotDataset(tmp_path / x) for x in "abc")
    _same_dataset(a, b)
    assert not np.array_equal(a.column("observation.state")[:10], c.column("observation.state")[:10])
    assert [a.episode_meta(e)["split"] for e in range(2)] == ["train", "ood"]
    assert a.info["splits"] == {"train": "0:1", "ood": "1:2"}
    assert a.episode_meta(0)["family"] == "atomic" and a.episode_meta(0)["success"]
    layout = json.loads(a.episode_meta(1)["layout"])
    assert layout["split"] == "ood" and make_task("atomic").classify_split(_layout(layout)) == "ood"
    assert a.missing_amc_features() == []
    assert r1["frames"] == a.num_frames and r1["frames_per_second"] > 0
    report = json.loads((tmp_path / "a/meta/amc_generation.json").read_text())
    assert report["success_rate"] == {"atomic": 1.0}
    # preview: rows = 3 cameras, 8 columns, 2x scale, a 42-px caption band
    (png,) = preview_dataset(tmp_path / "a")
    assert Image.open(png).size == (8 * SIZE[1] * 2, 3 * SIZE[0] * 2 + 42)


def _layout(d):
    from amc_jax.sim.tasks.base import Layout

    return Layout(family=d["family"], split=d["split"], seed=d["seed"], params=d["params"])


@pytest.mark.slow
def test_workers_give_the_same_dataset(tmp_path):
    generate(tmp_path / "one", _jobs(render=False), workers=1, progress_bar=False)
    generate(tmp_path / "two", _jobs(render=False), workers=2, progress_bar=False)
    _same_dataset(LeRobotDataset(tmp_path / "one"), LeRobotDataset(tmp_path / "two"))


def test_cli_without_images(tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["--task", "atomic", "--episodes", "2", "--out", str(out), "--no-images", "--quiet",
                 "--split", "both", "--seed", "3"]) == 0  # fmt: skip
    assert "wrote 3 episodes" in capsys.readouterr().out
    ds = LeRobotDataset(out)
    assert ds.camera_keys == [] and ds.info["splits"] == {"train": "0:2", "ood": "2:3"}
    with pytest.raises(SystemExit):
        main(["--task", "atomic", "--out", str(out), "--image-size", "4x4"])


@pytest.mark.parametrize("family", available_families())
def test_ood_layouts_never_in_train_split(family):
    task = make_task(family)
    rng = np.random.default_rng(0)
    train = [task.sample_layout(rng, "train") for _ in range(12)]
    ood = [task.sample_layout(rng, "ood") for _ in range(6)]
    assert all(lay.split == "train" for lay in train) and all(lay.split == "ood" for lay in ood)
    if task.classify_split(train[0]) is None:
        pytest.skip(f"{family} does not implement Task.classify_split")
    assert [task.classify_split(lay) for lay in train] == ["train"] * len(train)
    assert [task.classify_split(lay) for lay in ood] == ["ood"] * len(ood)


@pytest.mark.parametrize("family", available_families())
def test_every_family_resets_deterministically(family):
    """Same (family, seed, split) -> same layout, same start state and the same first expert steps."""
    envs = [SimEnv.make(family, 21, "train", SIZE, render=False) for _ in range(2)]
    try:
        assert envs[0].layout == envs[1].layout
        np.testing.assert_array_equal(envs[0].observe()["state"], envs[1].observe()["state"])
        gens = [e.task.expert(e, e.layout, e.rng_expert) for e in envs]
        for _ in range(5):
            (ta, xa), (tb, xb) = next(gens[0]), next(gens[1])
            assert ta == tb
            np.testing.assert_array_equal(xa, xb)
            sa, sb = envs[0].step_action(xa), envs[1].step_action(xb)
            np.testing.assert_array_equal(sa["state"], sb["state"])
            np.testing.assert_array_equal(sa["wrench"], sb["wrench"])
        assert envs[0].layout.to_json() == SimEnv.make(family, 21, "train", SIZE, render=False).layout.to_json()
    finally:
        for e in envs:
            e.close()


def test_quickstart_is_the_documented_cli_command(monkeypatch):
    from amc_jax.sim import generate as gen

    calls = []

    def fake(out, jobs, **kw):
        calls.append(jobs)
        return {"episodes": [], "frames": 0, "wall_seconds": 1.0, "frames_per_second": 0.0, "dropped": [],
                "success_rate": {}, "cpu_seconds_total": 0.0, "cpu_ms_per_frame": 0.0}  # fmt: skip

    monkeypatch.setattr(gen, "generate", fake)
    gen.quickstart_dataset("unused")
    gen.main(["--task", "all", "--episodes", "6", "--atomic-episodes", "72", "--split", "both", "--ood-episodes", "1",
              "--heldout-episodes", "1", "--workers", "2", "--out", "unused", "--quiet"])  # fmt: skip
    quick, cli = calls
    assert quick == cli
    counts = {}
    for job in quick:
        counts[(job.family, job.split)] = counts.get((job.family, job.split), 0) + 1
    assert counts[("atomic", "train")] == 72 and counts[("atomic", "ood")] == 1 and counts[("atomic", "heldout")] == 4
    for fam in set(available_families()) - {"atomic"}:
        assert counts[(fam, "train")] == 6 and counts[(fam, "ood")] == 1 and counts[(fam, "heldout")] == 1
    assert all(job.image_size == (96, 96) for job in quick)


def test_heldout_split_is_training_layouts_that_training_never_reads(tmp_path, capsys):
    """--heldout-episodes: written last under split "heldout", drawn from the train layout distribution with their
    own seeds (no train episode repeated), and invisible to the training source, the norm stats and steering."""
    from amc_jax.data import loader
    from amc_jax.data.loader import DataConfig
    from amc_jax.lerobot import select_episodes

    out = tmp_path / "held"
    assert main(["--task", "atomic", "--episodes", "2", "--heldout-episodes", "2", "--out", str(out),
                 "--no-images", "--quiet", "--seed", "3"]) == 0  # fmt: skip
    assert "wrote 4 episodes" in capsys.readouterr().out
    ds = LeRobotDataset(out)
    assert ds.info["splits"] == {"train": "0:2", "heldout": "2:4"}
    metas = [ds.episode_meta(e) for e in range(4)]
    layouts = [json.loads(m["layout"]) for m in metas]
    assert [m["split"] for m in metas] == ["train", "train", "heldout", "heldout"]
    assert all(lay["split"] == "train" for lay in layouts)  # the training layout distribution
    assert len({m["seed"] for m in metas}) == 4
    assert select_episodes(ds, splits=("heldout",)) == [2, 3]
    # the training source reads train episodes only
    cfg = DataConfig(dataset=str(out), labels=None, vision=False, read_threads=1)
    src = loader.make_source(cfg, split="train")
    assert src.episodes == [0, 1] and len(src) == sum(ds.episode_bounds(e)[1] - ds.episode_bounds(e)[0]
                                                       for e in (0, 1))  # fmt: skip
    assert loader.make_source(cfg, split="heldout").episodes == [2, 3]
    # the same train episodes as a dataset generated without a held-out split (seeds unchanged)
    plain = tmp_path / "plain"
    main(["--task", "atomic", "--episodes", "2", "--out", str(plain), "--no-images", "--quiet", "--seed", "3"])
    p = LeRobotDataset(plain)
    a, b = ds.episode_bounds(1)[1], p.num_frames
    assert a == b
    np.testing.assert_array_equal(ds.column("observation.state")[:a], p.column("observation.state"))
