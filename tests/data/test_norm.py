"""Quantile normalization and norm stats against float64 numpy and brute-force enumeration."""

from __future__ import annotations

import numpy as np
import pytest

from amc_jax.conventions import StateLayout
from amc_jax.data import norm
from tests.data.conftest import MemoryDataset


def _stats(d, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(500, d)) * rng.uniform(0.1, 3, size=d) + rng.normal(size=d)
    return norm.exact_stats(x), x


def test_normalize_matches_formula_and_round_trips():
    st, x = _stats(16)
    y = norm.normalize(x.astype(np.float32), st)
    ref = (x - st.q01) / (st.q99 - st.q01 + 1e-6) * 2 - 1
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(norm.unnormalize(y, st), x, rtol=1e-5, atol=1e-5)
    assert y.dtype == np.float32


def test_normalize_does_not_clip():
    st, x = _stats(4)
    far = st.q99 + 5 * (st.q99 - st.q01)
    y = norm.normalize(np.stack([far, st.q01 - 3 * (st.q99 - st.q01)]).astype(np.float32), st)
    np.testing.assert_allclose(y[0], 11.0, rtol=1e-4)
    np.testing.assert_allclose(y[1], -7.0, rtol=1e-4)


def test_padding_dims_untouched():
    st, _ = _stats(16)
    x = np.random.default_rng(1).normal(size=(3, 50, 32)).astype(np.float32)
    y = norm.normalize(x, st)
    assert y.shape == x.shape
    np.testing.assert_array_equal(y[..., 16:], x[..., 16:])
    np.testing.assert_array_equal(norm.unnormalize(y, st)[..., 16:], x[..., 16:])
    with pytest.raises(ValueError, match="width 8"):
        norm.normalize(np.zeros((2, 8)), st)


def test_normalize_accepts_jax_arrays():
    import jax.numpy as jnp

    st, x = _stats(16)
    y = norm.normalize(jnp.asarray(x[:, :16], jnp.float32), st)
    np.testing.assert_allclose(np.asarray(y), norm.normalize(x.astype(np.float32), st), rtol=1e-5, atol=1e-5)


def test_exact_stats_vs_numpy():
    st, x = _stats(7, seed=3)
    np.testing.assert_allclose(st.q01, np.quantile(x, 0.01, axis=0))
    np.testing.assert_allclose(st.q99, np.quantile(x, 0.99, axis=0))
    np.testing.assert_allclose(st.mean, x.mean(0))
    np.testing.assert_allclose(st.std, x.std(0))


def test_streaming_histogram_within_one_bin():
    rng = np.random.default_rng(5)
    x = np.concatenate([rng.normal(size=(20000, 3)), rng.exponential(size=(20000, 3))])
    sq = norm.StreamingQuantiles(3, bins=4000)
    for part in np.array_split(x, 7):
        sq.observe_range(part)
    for part in np.array_split(x, 7):
        sq.add(part)
    st = sq.stats()
    width = (x.max(0) - x.min(0)) / 4000
    for q, got in ((0.01, st.q01), (0.99, st.q99)):
        assert np.all(np.abs(got - np.quantile(x, q, axis=0)) <= width)
    np.testing.assert_allclose(st.mean, x.mean(0), rtol=1e-9)
    np.testing.assert_allclose(st.std, x.std(0), rtol=1e-6)


def _brute_chunks(ds, episodes, horizon, delta):
    """Every unpadded chunk step as a row, by explicit loops."""
    s, a = ds.column("observation.state"), ds.column("action")[:, :16]
    mask = StateLayout.from_dims(16).delta_mask()
    rows = []
    for ep in episodes:
        lo, hi = ds.episode_bounds(ep)
        for f in range(lo, hi):
            for h in range(horizon):
                if f + h >= hi:
                    break
                r = a[f + h].astype(np.float64).copy()
                if delta:
                    r[mask] -= s[f][mask]
                rows.append(r)
    return np.array(rows)


@pytest.mark.parametrize("mode", ["delta", "absolute"])
def test_compute_stats_train_split_only(mode):
    lengths, splits = [12, 60, 7, 30, 25], ["train", "train", "train", "ood", "train"]
    fam = ["atomic"] * 5
    ds = MemoryDataset(lengths, splits, fam, ood_scale=1000.0)
    st = norm.compute_norm_stats(ds, action_mode=mode, action_horizon=50)
    train = [0, 1, 2, 4]
    frames = np.concatenate([np.arange(*ds.episode_bounds(e)) for e in train])
    state = ds.column("observation.state")[frames].astype(np.float64)
    np.testing.assert_allclose(st["state"].q01, np.quantile(state, 0.01, axis=0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(st["state"].q99, np.quantile(state, 0.99, axis=0), rtol=1e-6, atol=1e-6)
    ref = _brute_chunks(ds, train, 50, mode == "delta")
    np.testing.assert_allclose(st["actions"].q01, np.quantile(ref, 0.01, axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st["actions"].q99, np.quantile(ref, 0.99, axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st["actions"].mean, ref.mean(0), rtol=1e-5, atol=1e-6)
    w = ds.column("observation.wrench")[frames].reshape(-1, 6).astype(np.float64)
    np.testing.assert_allclose(st["wrench"].q99, np.quantile(w, 0.99, axis=0), rtol=1e-6)
    assert st.meta["action_mode"] == mode and st.meta["num_frames"] == len(frames)
    assert st.meta["num_action_steps"] == len(ref)
    # the extreme ood episode does not move the stats: same as a dataset whose ood episode is tame
    tame = norm.compute_norm_stats(MemoryDataset(lengths, splits, fam, ood_scale=1.0), action_mode=mode)
    for k in ("state", "actions", "wrench"):
        np.testing.assert_allclose(st[k].q99, tame[k].q99, rtol=1e-6)
        np.testing.assert_allclose(st[k].q01, tame[k].q01, rtol=1e-6)
    # ... whereas including it would
    both = norm.compute_norm_stats(ds, action_mode=mode, splits=("train", "ood"))
    assert np.max(np.abs(both["state"].q99 - st["state"].q99)) > 1.0


def test_histogram_path_close_to_exact():
    ds = MemoryDataset([300, 500], ["train", "train"], ["fruit", "fruit"])
    exact = norm.compute_norm_stats(ds, max_exact_values=10**9)
    hist = norm.compute_norm_stats(ds, max_exact_values=0, bins=20000)
    assert hist.meta["method"] == "histogram" and exact.meta["method"] == "exact"
    # bound: one bin width plus the gap between the two order statistics numpy interpolates between
    x = np.sort(ds.column("observation.state").astype(np.float64), axis=0)
    width = (x[-1] - x[0]) / 20000
    for q, got in ((0.01, hist["state"].q01), (0.99, hist["state"].q99)):
        k = int(np.floor(q * (len(x) - 1)))
        assert np.all(np.abs(got - np.quantile(x, q, axis=0)) <= x[k + 1] - x[k] + width + 1e-12)
    for k in ("actions", "wrench"):
        span = exact[k].q99 - exact[k].q01 + 1e-9
        assert np.max(np.abs(hist[k].q01 - exact[k].q01) / span) < 5e-3
        assert np.max(np.abs(hist[k].q99 - exact[k].q99) / span) < 5e-3


def test_family_filter_and_no_episodes(dataset):
    st = norm.compute_norm_stats(dataset, families=("atomic",))
    assert st.meta["num_episodes"] == 2
    with pytest.raises(ValueError, match="no episodes"):
        norm.compute_norm_stats(dataset, families=("nonexistent",))


def test_json_round_trip(tmp_path, dataset):
    st = norm.compute_norm_stats(dataset)
    p = tmp_path / "sub" / "stats.json"
    st.save(p)
    back = norm.NormStats.load(p)
    assert back.meta == st.meta
    for k in st.stats:
        for f in ("q01", "q99", "mean", "std"):
            np.testing.assert_array_equal(getattr(back[k], f), getattr(st[k], f))
    with pytest.raises(FileNotFoundError, match="compute_norm_stats"):
        norm.NormStats.load(tmp_path / "missing.json")
    with pytest.raises(KeyError, match="no key 'nope'"):
        back["nope"]


def test_keystats_validation():
    with pytest.raises(ValueError, match="share one shape"):
        norm.KeyStats(q01=np.zeros(3), q99=np.ones(4), mean=np.zeros(3), std=np.ones(3))
    with pytest.raises(ValueError, match="q99 < q01"):
        norm.KeyStats(q01=np.ones(3), q99=np.zeros(3), mean=np.zeros(3), std=np.ones(3))
