"""Action chunks and force-state windows, checked sample by sample against the coded wrench values."""

from __future__ import annotations

import numpy as np
import pytest

from amc_jax.conventions import StateLayout
from amc_jax.data import chunks
from tests.data.conftest import MemoryDataset


@pytest.fixture
def ds():
    return MemoryDataset([12, 60, 7], ["train"] * 3, ["atomic"] * 3)


def test_action_chunk_padding_at_episode_end(ds):
    a, s = ds.column("action"), ds.column("observation.state")
    lo, hi = ds.episode_bounds(1)
    frames = np.array([lo, hi - 30, hi - 1])
    chunk, pad = chunks.action_chunks(a, s, frames, lo, hi, 50)
    assert chunk.shape == (3, 50, 32) and pad.shape == (3, 50)
    np.testing.assert_array_equal(chunk[0], a[lo : lo + 50])
    assert not pad[0].any()
    np.testing.assert_array_equal(chunk[1, :30], a[hi - 30 : hi])
    np.testing.assert_array_equal(chunk[1, 30:], np.broadcast_to(a[hi - 1], (20, 32)))
    np.testing.assert_array_equal(pad[1], np.arange(50) >= 30)
    np.testing.assert_array_equal(pad[2], np.arange(50) >= 1)
    with pytest.raises(IndexError, match="episode"):
        chunks.action_chunks(a, s, np.array([hi]), lo, hi, 50)


def test_delta_actions_round_trip(ds):
    a, s = ds.column("action"), ds.column("observation.state")
    lo, hi = ds.episode_bounds(0)
    mask = StateLayout.from_dims(16).delta_mask()
    frames = np.arange(lo, hi)
    absolute, _ = chunks.action_chunks(a, s, frames, lo, hi, 50)
    delta, _ = chunks.action_chunks(a, s, frames, lo, hi, 50, mask)
    f = 3
    np.testing.assert_allclose(delta[f, :, :16][:, mask], absolute[f, :, :16][:, mask] - s[lo + f][mask], atol=1e-6)
    np.testing.assert_array_equal(delta[f, :, 7], absolute[f, :, 7])  # grippers absolute
    np.testing.assert_array_equal(delta[f, :, 15], absolute[f, :, 15])
    np.testing.assert_array_equal(delta[..., 16:], absolute[..., 16:])
    back = chunks.to_absolute(delta, s[frames], mask)
    np.testing.assert_allclose(back, absolute, atol=1e-6)


def _decode(x):
    """Wrench code 1000 f + 100 k + 10 arm + c -> (f, k, arm) of channel 0."""
    f = np.floor(x / 1000)
    return f, np.floor((x - 1000 * f) / 100), np.floor((x % 100) / 10)


def test_slow_window_at_episode_start_zero_padded(ds):
    w, s = ds.column("observation.wrench"), ds.column("observation.state")
    lo, _ = ds.episode_bounds(1)
    anchor = lo + 5  # frames lo .. lo+5 exist: 24 samples
    x, v = chunks.slow_window(w, s, anchor, lo)
    assert x.shape == (2, 120, 22) and v.shape == (2, 120)
    np.testing.assert_array_equal(v, np.broadcast_to(np.arange(120) >= 96, (2, 120)))
    np.testing.assert_array_equal(x[:, :96], 0.0)
    f, k, arm = _decode(x[:, 96:, 0])
    np.testing.assert_array_equal(f, np.broadcast_to(np.repeat(np.arange(lo, anchor + 1), 4), (2, 24)))
    np.testing.assert_array_equal(k, np.broadcast_to(np.tile(np.arange(4), 6), (2, 24)))
    np.testing.assert_array_equal(arm, np.array([[0] * 24, [1] * 24]))
    np.testing.assert_array_equal(x[:, 96:, 1:6] - x[:, 96:, :1], np.broadcast_to(np.arange(1, 6), (2, 24, 5)))
    # state channels: the frame's state, held constant over its 4 samples
    np.testing.assert_array_equal(x[0, 96:, 6:], np.repeat(s[lo : anchor + 1], 4, axis=0))
    np.testing.assert_array_equal(x[1, 96:, 6:], x[0, 96:, 6:])
    # a deep anchor is fully valid and ends with the anchor's newest sample
    x, v = chunks.slow_window(w, s, lo + 40, lo)
    assert v.all() and tuple(int(t) for t in [*_decode(x[0, -1, 0])]) == (lo + 40, 3, 0)
    assert tuple(int(t) for t in _decode(x[1, 0, 0])) == (lo + 11, 0, 1)


@pytest.mark.parametrize("offset", [0, 10, 20, 30, 40])
def test_fast_window_validity_per_offset(ds, offset):
    w, s = ds.column("observation.wrench"), ds.column("observation.state")
    lo, hi = ds.episode_bounds(1)
    anchor = lo + 2
    x, v = chunks.fast_window(w, s, anchor, hi, offset)
    n_valid = min(4 * offset, 40)
    np.testing.assert_array_equal(v, np.broadcast_to(np.arange(40) >= 40 - n_valid, (2, 40)))
    np.testing.assert_array_equal(x[~v], 0.0)
    if n_valid:
        f, k, _ = _decode(x[0, v[0], 0])
        assert f.min() == max(anchor + 1, anchor + offset - 9) and f.max() == anchor + offset
        assert k[-1] == 3  # the newest sample sits in the last slot


def test_fast_window_past_episode_end(ds):
    w, s = ds.column("observation.wrench"), ds.column("observation.state")
    lo, hi = ds.episode_bounds(1)
    anchor = hi - 4  # 3 post-anchor frames left in the episode
    x, v = chunks.fast_window(w, s, anchor, hi, 10)
    # window frames anchor+1 .. anchor+10; only anchor+1 .. hi-1 exist
    np.testing.assert_array_equal(v[0], np.repeat(np.arange(anchor + 1, anchor + 11) < hi, 4))
    assert v[0].sum() == 12
    f, _, _ = _decode(x[0, v[0], 0])
    assert f.max() == hi - 1
    np.testing.assert_array_equal(x[:, ~v[0]], 0.0)


def test_window_lengths_must_be_frame_multiples(ds):
    w, s = ds.column("observation.wrench"), ds.column("observation.state")
    with pytest.raises(ValueError, match="multiple of 4"):
        chunks.slow_window(w, s, 5, 0, samples=118)
    with pytest.raises(ValueError, match="offset"):
        chunks.fast_window(w, s, 5, 12, -1)


def test_wrench_only_channels(ds):
    w, s = ds.column("observation.wrench"), ds.column("observation.state")
    x, _ = chunks.slow_window(w, s, 8, 0, with_state=False)
    assert x.shape == (2, 120, 6)


def test_future_window_starts_after_the_anchor(ds):
    w, s = ds.column("observation.wrench"), ds.column("observation.state")
    lo, hi = ds.episode_bounds(1)
    anchor = hi - 20  # 19 future frames = 76 samples exist
    x, v = chunks.future_window(w, s, anchor, hi, samples=200)
    assert x.shape == (2, 200, 22)
    np.testing.assert_array_equal(v, np.broadcast_to(np.arange(200) < 76, (2, 200)))
    f, k, arm = _decode(x[:, :76, 0])
    np.testing.assert_array_equal(f[0], np.repeat(np.arange(anchor + 1, hi), 4))  # slot j = future step j + 1
    np.testing.assert_array_equal(k[1], np.tile(np.arange(4), 19))
    assert (arm[1] == 1).all() and np.all(x[:, 76:] == 0)


def _brute_window(w, s, lo, hi, first_sample, n, valid_sample):
    """Sample-by-sample reference: episode-relative sample t = 4 (frame - lo) + k, slot j <-> t = first_sample + j."""
    x = np.zeros((2, n, 22), np.float32)
    v = np.zeros((2, n), bool)
    for j in range(n):
        t = first_sample + j
        frame, k = lo + t // 4, t % 4
        if not valid_sample(t, frame):
            continue
        for arm in range(2):
            x[arm, j, :6] = w[frame, k, arm]
            x[arm, j, 6:] = s[frame]
            v[arm, j] = True
    return x, v


def test_windows_match_sample_by_sample_reference():
    from hypothesis import given
    from hypothesis import settings
    from hypothesis import strategies as st

    ds = MemoryDataset([3, 45, 17], ["train"] * 3, ["atomic"] * 3, seed=2)
    w, s = ds.column("observation.wrench"), ds.column("observation.state")

    @settings(max_examples=40, deadline=None, derandomize=True)
    @given(ep=st.integers(0, 2), rel=st.integers(0, 44), offset=st.sampled_from([0, 10, 20, 30, 40]))
    def check(ep, rel, offset):
        lo, hi = ds.episode_bounds(ep)
        f = lo + rel % (hi - lo)
        a = f - lo  # anchor's episode-relative frame; its newest sample is t = 4 a + 3
        x, v = chunks.slow_window(w, s, f, lo)
        rx, rv = _brute_window(w, s, lo, hi, 4 * a + 4 - 120, 120, lambda t, fr: t >= 0)
        np.testing.assert_array_equal(v, rv)
        np.testing.assert_array_equal(x, rx)
        x, v = chunks.fast_window(w, s, f, hi, offset)
        end = 4 * (a + offset) + 4  # exclusive: newest sample at the frame f + offset
        rx, rv = _brute_window(w, s, lo, hi, end - 40, 40, lambda t, fr: t >= 4 * a + 4 and fr < hi)
        np.testing.assert_array_equal(v, rv)
        np.testing.assert_array_equal(x, rx)

    check()
