"""make_dataset: batch layout, exact resume, per-host sharding, determinism, fake mode, to_global."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from amc_jax.data import DataConfig
from amc_jax.data import image
from amc_jax.data import make_dataset
from amc_jax.data import norm
from amc_jax.data import spec as spec_lib
from amc_jax.data import to_global


@pytest.fixture
def cfg():
    return DataConfig(
        dataset="/nonexistent", labels=None, image_size=(16, 16), max_token_len=48, read_threads=1, read_buffer=2
    )


@pytest.fixture
def stats(dataset):
    return norm.compute_norm_stats(dataset)


def _make(cfg, dataset, stats, tokenizer, **kw):
    kw = {"seed": 0, "global_batch": 4, "shard_index": 0, "shard_count": 1, **kw}
    return make_dataset(cfg, dataset=dataset, norm_stats=stats, tokenizer=tokenizer, **kw)


def _eq(a, b):
    flat_a, tree_a = jax.tree.flatten(a)
    flat_b, tree_b = jax.tree.flatten(b)
    return tree_a == tree_b and all(np.array_equal(x, y) for x, y in zip(flat_a, flat_b))


def test_batches_match_layout(cfg, dataset, stats, tokenizer):
    it = iter(_make(cfg, dataset, stats, tokenizer))
    b = next(it)
    spec_lib.check_batch(b, cfg.spec(), 4)
    assert b["image"]["base_0_rgb"].shape == (4, 16, 16, 3)
    vf = cfg.replace(vision=False)
    b2 = next(iter(_make(vf, dataset, stats, tokenizer)))
    assert b2["image"] == {} and b2["image_mask"] == {}
    spec_lib.check_batch(b2, vf.spec(), 4)


def test_iterator_state_resumes_exactly(cfg, dataset, stats, tokenizer):
    it = iter(_make(cfg, dataset, stats, tokenizer))
    for _ in range(3):
        next(it)
    state = it.get_state()
    expected = [next(it) for _ in range(3)]
    fresh = iter(_make(cfg, dataset, stats, tokenizer))
    fresh.set_state(state)
    for want in expected:
        assert _eq(next(fresh), want)


def test_resume_across_epoch_boundary(cfg, dataset, stats, tokenizer):
    n_batches = 104 // 4  # one epoch of the train split
    it = iter(_make(cfg.replace(vision=False), dataset, stats, tokenizer))
    for _ in range(n_batches - 1):
        next(it)
    state = it.get_state()
    expected = [next(it) for _ in range(2)]
    fresh = iter(_make(cfg.replace(vision=False), dataset, stats, tokenizer))
    fresh.set_state(state)
    assert all(_eq(next(fresh), w) for w in expected)


def test_epochs_cover_train_split_and_reshuffle(cfg, dataset, stats, tokenizer):
    vf = cfg.replace(vision=False)
    it = iter(_make(vf, dataset, stats, tokenizer, global_batch=8))
    epoch = [next(it)["frame_index"] for _ in range(13)]  # 104 train frames = 13 batches
    seen = np.concatenate(epoch)
    train_frames = set(range(0, 79)) | set(range(109, 134))
    assert sorted(seen.tolist()) == sorted(train_frames)
    nxt = np.concatenate([next(it)["frame_index"] for _ in range(13)])
    assert sorted(nxt.tolist()) == sorted(train_frames) and not np.array_equal(nxt, seen)


def test_per_host_sharding_disjoint_and_covering(cfg, dataset, stats, tokenizer):
    vf = cfg.replace(vision=False)
    shards = []
    for host in range(4):
        ds = _make(vf, dataset, stats, tokenizer, shard_index=host, shard_count=4, global_batch=8, num_epochs=1)
        shards.append(np.concatenate([b["frame_index"] for b in ds]))
    sets = [set(s.tolist()) for s in shards]
    assert all(len(s) == len(x) for s, x in zip(sets, shards))  # no repeats inside a host's epoch
    for i in range(4):
        for j in range(i + 1, 4):
            assert not sets[i] & sets[j]
    assert set().union(*sets) == set(range(0, 79)) | set(range(109, 134))  # 104 = 4 * 26: nothing dropped
    assert len({len(s) for s in shards}) == 1
    with pytest.raises(ValueError, match="not divisible"):
        _make(vf, dataset, stats, tokenizer, shard_index=0, shard_count=3, global_batch=8)


def test_seeded_determinism_and_augmentation_off_at_eval(cfg, dataset, stats, tokenizer):
    a = next(iter(_make(cfg, dataset, stats, tokenizer, seed=5)))
    b = next(iter(_make(cfg, dataset, stats, tokenizer, seed=5)))
    assert _eq(a, b)
    c = next(iter(_make(cfg, dataset, stats, tokenizer, seed=6)))
    assert not np.array_equal(a["frame_index"], c["frame_index"])
    # same frames, train vs eval: eval images are the plain resized frames, training images are augmented
    ev = next(iter(_make(cfg, dataset, stats, tokenizer, seed=5, train=False, num_epochs=1)))
    tr = next(iter(_make(cfg, dataset, stats, tokenizer, seed=5, train=True)))
    np.testing.assert_array_equal(ev["frame_index"], tr["frame_index"])
    for i, f in enumerate(ev["frame_index"]):
        raw = dataset.images("observation.images.base", [int(f)])[0]
        np.testing.assert_array_equal(ev["image"]["base_0_rgb"][i], image.resize_with_pad(raw, (16, 16)))
    assert not np.array_equal(tr["image"]["base_0_rgb"], ev["image"]["base_0_rgb"])
    no_aug = next(iter(_make(cfg.replace(augment=False), dataset, stats, tokenizer, seed=5)))
    np.testing.assert_array_equal(no_aug["image"]["base_0_rgb"], ev["image"]["base_0_rgb"])


def test_eval_split_and_fixed_offset(cfg, dataset, stats, tokenizer):
    vf = cfg.replace(vision=False)
    ds = _make(vf, dataset, stats, tokenizer, split="ood", global_batch=8, drop_remainder=False, rtc_offset=20)
    batches = list(ds)
    frames = np.concatenate([b["frame_index"] for b in batches])
    assert sorted(frames.tolist()) == list(range(79, 109))  # one pass over the ood episode
    assert all((b["rtc_offset"] == 20).all() for b in batches)


def test_stats_mismatch_errors(cfg, dataset, stats, tokenizer):
    with pytest.raises(ValueError, match="action_mode='delta'.*'absolute'"):
        _make(cfg.replace(action_mode="absolute"), dataset, stats, tokenizer)
    with pytest.raises(ValueError, match=r"wrench_channels=10, but the dataset gives 22 \(6 wrench \+ 16 state"):
        _make(cfg.replace(wrench_channels=10), dataset, stats, tokenizer)
    with pytest.raises(ValueError, match="dataset path"):
        DataConfig()
    with pytest.raises(ValueError, match="flow_mask"):
        DataConfig(dataset="x", flow_mask="arms")


def test_wrench_only_channels(cfg, dataset, stats, tokenizer):
    """wrench_channels=6 drops the state channels; the source must agree."""
    c6 = cfg.replace(wrench_channels=6, vision=False)
    from amc_jax.data import make_source

    src = make_source(c6, dataset=dataset)
    assert src.wrench_channels == 6
    b = next(iter(_make(c6, dataset, stats, tokenizer)))
    assert b["wrench_slow"].shape == (4, 2, 120, 6) and b["wrench_fast"].shape == (4, 2, 40, 6)


def test_fake_mode_shapes_and_resume():
    cfg = DataConfig(fake=True, image_size=(8, 8), max_token_len=12, fake_len=64, read_threads=1, read_buffer=2)
    it = iter(make_dataset(cfg, seed=1, global_batch=4, shard_index=0, shard_count=1))
    b = next(it)
    spec_lib.check_batch(b, cfg.spec(), 4)
    assert set(b["rtc_offset"].tolist()) <= {0, 10, 20, 30, 40}
    state = it.get_state()
    want = next(it)
    it2 = iter(make_dataset(cfg, seed=1, global_batch=4, shard_index=0, shard_count=1))
    it2.set_state(state)
    assert _eq(next(it2), want)


def test_to_global_on_a_mesh():
    devices = np.array(jax.devices()[:8]).reshape(4, 2)
    mesh = jax.sharding.Mesh(devices, ("data", "fsdp"))
    cfg = DataConfig(fake=True, image_size=(8, 8), max_token_len=12, fake_len=64, read_threads=1, read_buffer=2)
    b = next(iter(make_dataset(cfg, seed=0, global_batch=8, shard_index=0, shard_count=1)))
    g = to_global(b, mesh, P(("data", "fsdp")))
    assert g["actions"].shape == (8, 50, 32) and g["image"]["base_0_rgb"].shape == (8, 8, 8, 3)
    assert len(g["actions"].sharding.device_set) == 8
    np.testing.assert_array_equal(np.asarray(g["wrench_fast"]), b["wrench_fast"])
    assert g["rtc_offset"].sharding.spec == P(("data", "fsdp"))


@pytest.mark.slow
def test_worker_processes_match_in_process_and_resume(cfg, dataset, stats, tokenizer):
    """mp_prefetch with 2 workers: same batches as in-process, and get_state/set_state resume exactly."""
    mp = cfg.replace(num_workers=2, vision=False)
    ref = iter(_make(mp.replace(num_workers=0), dataset, stats, tokenizer))
    want = [next(ref) for _ in range(6)]
    it = iter(_make(mp, dataset, stats, tokenizer))
    got = [next(it) for _ in range(3)]
    state = it.get_state()
    it2 = iter(_make(mp, dataset, stats, tokenizer))
    it2.set_state(state)
    got += [next(it2) for _ in range(3)]
    assert all(_eq(g, w) for g, w in zip(got, want))


def test_future_wrench_for_b1(cfg, dataset, stats, tokenizer):
    c = cfg.replace(vision=False, future_samples=200)
    b = next(iter(_make(c, dataset, stats, tokenizer)))
    spec_lib.check_batch(b, c.spec(), 4)
    assert b["wrench_future"].shape == (4, 2, 200, 22) and b["future_valid"].shape == (4, 2, 200)
    w = dataset.column("observation.wrench")
    for i, f in enumerate(b["frame_index"]):
        f = int(f)
        ep = next(
            e for e in range(dataset.num_episodes) if dataset.episode_bounds(e)[0] <= f < dataset.episode_bounds(e)[1]
        )
        stop = dataset.episode_bounds(ep)[1]
        n = min(200, 4 * (stop - f - 1))
        np.testing.assert_array_equal(b["future_valid"][i, 0], np.arange(200) < n)
        if n:
            raw = w[f + 1, 0, 1]  # first future sample: frame f + 1, sample 0, left arm
            np.testing.assert_allclose(b["wrench_future"][i, 1, 0, :6], norm.normalize(raw, stats["wrench"]), rtol=1e-5)
    with pytest.raises(ValueError, match="multiple of 4"):
        DataConfig(dataset="x", future_samples=202)


def test_labeled_arm_mask_requires_labels(cfg, dataset, stats, tokenizer, tmp_path):
    with pytest.raises(ValueError, match="needs FK labels"):
        _make(cfg.replace(flow_mask="labeled_arms"), dataset, stats, tokenizer)
    # with a sidecar next to the dataset ("auto"), the z_T mask follows the labels
    from tests.data.conftest import random_labels

    arrays = random_labels(dataset.num_frames, seed=9)
    (tmp_path / "amc_labels").mkdir()
    np.savez(tmp_path / "amc_labels" / "labels.npz", **arrays)
    zt = cfg.replace(dataset=str(tmp_path), labels="auto", flow_mask="labeled_arms", vision=False)
    b = next(iter(_make(zt, dataset, stats, tokenizer)))
    for i, f in enumerate(b["frame_index"]):
        np.testing.assert_array_equal(b["label_kind"][i], arrays["label_kind"][f])
        right_on = arrays["label_kind"][f][0] in (1, 2, 4)
        assert b["flow_mask"][i, :, 8:15].min() == b["flow_mask"][i, :, 8:15].max() == float(right_on)
        assert b["flow_mask"][i, :, [7, 15]].max() == 0.0


def test_spec_matches_workspace_batch_layout():
    """Every key of WORKSPACE.md "Training batch" is in the spec with the documented dtype and shape."""
    import pathlib
    import re

    text = (pathlib.Path(__file__).resolve().parents[2] / "WORKSPACE.md").read_text()
    block = text.split("### Training batch", 1)[1].split("```")[1]
    pat = re.compile(r"(\w+):\s+(?:\{[^}]*\}:\s*|same keys:\s*)?(uint8|bool|f32|i32)\s*\(([^)]*)\)")
    found = pat.findall(block)
    assert len(found) >= 14, found
    cfg = DataConfig(fake=True, image_size=(24, 32), max_token_len=40, wrench_channels=22)
    spec = cfg.spec()
    dims = {"H": 50, "S": 40, "h": 24, "w": 32, "C": 22}
    dtypes = {"uint8": np.uint8, "bool": np.bool_, "f32": np.float32, "i32": np.int32}
    for key, dt, shape in found:
        parts = [p.strip() for p in shape.split(",") if p.strip()]
        assert parts[0] == "B", (key, shape)
        want = tuple(dims[p] if p in dims else int(p) for p in parts[1:])
        entries = spec[key].values() if isinstance(spec[key], dict) else [spec[key]]
        assert spec[key], key
        for got_shape, got_dtype in entries:
            assert (tuple(got_shape), np.dtype(got_dtype)) == (want, np.dtype(dtypes[dt])), key


def test_iterator_round_trips_through_orbax(cfg, dataset, stats, tokenizer, tmp_path):
    """The trainer stores the iterator with grain.checkpoint inside an orbax CheckpointManager: resume is exact."""
    import grain
    import orbax.checkpoint as ocp

    vf = cfg.replace(vision=False)
    it = iter(_make(vf, dataset, stats, tokenizer))
    for _ in range(4):
        next(it)
    mngr = ocp.CheckpointManager(tmp_path / "ckpt", item_handlers={"data": grain.checkpoint.CheckpointHandler()})
    mngr.save(4, args=ocp.args.Composite(data=grain.checkpoint.CheckpointSave(it)))
    mngr.wait_until_finished()
    want = [next(it) for _ in range(2)]
    fresh = iter(_make(vf, dataset, stats, tokenizer))
    mngr.restore(4, args=ocp.args.Composite(data=grain.checkpoint.CheckpointRestore(fresh)))
    assert all(_eq(next(fresh), w) for w in want)
    mngr.close()


def test_dataset_without_wrench(cfg, dataset, tokenizer):
    del dataset._cols["observation.wrench"], dataset.features["observation.wrench"]
    st = norm.compute_norm_stats(dataset, wrench_key=None)
    assert "wrench" not in st
    c = cfg.replace(wrench_key=None, vision=False, future_samples=8)
    b = next(iter(_make(c, dataset, st, tokenizer)))
    spec_lib.check_batch(b, c.spec(), 4)
    for k in ("wrench_slow", "wrench_fast", "wrench_future"):
        assert not b[k].any()
    assert not b["slow_valid"].any() and not b["fast_valid"].any() and not b["future_valid"].any()


def test_config_normalizes_lists_and_is_hashable():
    a = DataConfig(dataset="d", image_size=[96, 128], rtc_offsets=[0, 10], camera_map=[["base_0_rgb", "cam"]],
                   families="fruit", splits=["train"])  # fmt: skip
    b = DataConfig(dataset="d", image_size=(96, 128), rtc_offsets=(0, 10), camera_map=(("base_0_rgb", "cam"),),
                   families=("fruit",), splits=("train",))  # fmt: skip
    assert a == b and hash(a) == hash(b)
    with pytest.raises(ValueError, match="RTC offset 60"):
        DataConfig(dataset="d", rtc_offsets=(0, 60))
