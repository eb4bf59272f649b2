"""Per-example transforms: normalization, DCT targets vs scipy, flow masks, images, tokenization, errors."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.fft

from amc_jax.data import labels as labels_lib
from amc_jax.data import norm
from amc_jax.data import spec as spec_lib
from amc_jax.data import transforms as tf
from amc_jax.data.source import LeRobotSource
from tests.data.conftest import random_labels


@pytest.fixture
def stats(dataset):
    return norm.compute_norm_stats(dataset, action_mode="delta")


@pytest.fixture
def src(dataset):
    return LeRobotSource(dataset, labels=labels_lib.ArrayLabels(random_labels(dataset.num_frames, seed=2)))


def _transform(stats, tokenizer, **kw):
    kw = {"image_size": (24, 24), "max_token_len": 48, **kw}
    return tf.SampleTransform(stats=stats, tokenizer=tokenizer, **kw)


def _scipy_lowpass(y, k):
    """Reference: orthonormal DCT-II along axis 0, keep k coefficients, inverse (scipy)."""
    c = scipy.fft.dct(np.asarray(y, np.float64), type=2, norm="ortho", axis=0)
    c[k:] = 0.0
    return scipy.fft.idct(c, type=2, norm="ortho", axis=0)


def test_full_chain_matches_batch_layout(src, stats, tokenizer):
    t = _transform(stats, tokenizer)
    ex = t(src[17], np.random.default_rng(0))
    spec_lib.check_example(ex, t.spec)
    assert ex["rtc_offset"] in (0, 10, 20, 30, 40)
    no_vis = _transform(stats, tokenizer, vision=False)
    ex2 = no_vis(LeRobotSource(src.dataset, with_images=False)[17], np.random.default_rng(0))
    assert ex2["image"] == {} and ex2["image_mask"] == {}
    spec_lib.check_example(ex2, no_vis.spec)


@pytest.mark.parametrize("kinds", [(1, 0), (0, 2), (4, 1), (3, 0), (0, 0)])
def test_dct_target_and_flow_mask_channels(src, stats, kinds):
    x = dict(src[30])
    x["label_kind"] = np.array(kinds, np.int32)
    x = tf.Normalize(stats)(tf.SelectRtcOffset(offset=10)(x, None))
    out = tf.FlowTargets(state_dim=16, k=3)(x)
    a = x["actions"]
    right, left = np.arange(8, 15), np.arange(0, 7)
    expect = np.zeros((50, 32))
    mask = np.zeros((50, 32))
    for arm, dims in ((0, right), (1, left)):
        if kinds[arm] in (1, 2, 4):  # drop (3) and none (0) are not labeled
            expect[:, dims] = _scipy_lowpass(a[:, dims], 3)
            mask[:, dims] = 1
    np.testing.assert_allclose(out["dct_target"], expect, atol=2e-5)
    np.testing.assert_array_equal(out["flow_mask"], mask)
    assert out["flow_mask"][:, [7, 15]].sum() == 0 and out["flow_mask"][:, 16:].sum() == 0  # grippers, padding
    full = tf.FlowTargets(mode="action_dims")(x)["flow_mask"]
    np.testing.assert_array_equal(full, np.broadcast_to(np.arange(32) < 16, (50, 32)))
    assert tf.FlowTargets(mode="all")(x)["flow_mask"].min() == 1.0


def test_dct_commutes_with_normalization(src, stats):
    """The low-pass of the normalized chunk equals the normalized low-pass of the raw chunk (affine per dim)."""
    x = dict(src[8])
    x["label_kind"] = np.array([1, 1], np.int32)
    raw = x["actions"][:, :16]
    lp_then_norm = norm.normalize(_scipy_lowpass(raw, 3).astype(np.float32), stats["actions"])
    y = tf.FlowTargets()(tf.Normalize(stats)(tf.SelectRtcOffset(offset=0)(x, None)))
    dims = np.r_[0:7, 8:15]
    np.testing.assert_allclose(y["dct_target"][:, dims], lp_then_norm[:, dims], atol=5e-5)


def test_normalize_windows_keep_invalid_slots_zero(src, stats):
    x = tf.SelectRtcOffset(offset=20)(src[2], None)  # frame 2 of episode 0: slow window mostly before the start
    y = tf.Normalize(stats)(x)
    v = y["slow_valid"]
    assert v.sum() == 2 * 12 and np.all(y["wrench_slow"][~v] == 0)
    w = norm.normalize(x["wrench_slow"][..., :6], stats["wrench"])
    s = norm.normalize(x["wrench_slow"][..., 6:], stats["state"])
    np.testing.assert_allclose(y["wrench_slow"][v], np.concatenate([w, s], -1)[v], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(y["state"][:16], norm.normalize(x["state"][:16], stats["state"]), atol=1e-6)
    np.testing.assert_array_equal(y["state"][16:], 0.0)
    np.testing.assert_array_equal(y["actions"][:, 16:], 0.0)


def test_rtc_offset_selection(src):
    x = src[25]
    for i, o in enumerate((0, 10, 20, 30, 40)):
        y = tf.SelectRtcOffset(offset=o)(x, None)
        assert y["rtc_offset"] == o and "wrench_fast_all" not in y
        np.testing.assert_array_equal(y["wrench_fast"], x["wrench_fast_all"][i])
        np.testing.assert_array_equal(y["fast_valid"], x["fast_valid_all"][i])
    seen = {int(tf.SelectRtcOffset()(x, np.random.default_rng(s))["rtc_offset"]) for s in range(40)}
    assert seen == {0, 10, 20, 30, 40}
    with pytest.raises(ValueError, match="not among"):
        tf.SelectRtcOffset(offset=5)(x, None)


def test_tokenize_uses_prompt_and_normalized_state(src, stats, tokenizer):
    t = _transform(stats, tokenizer)
    x = src[12]
    ex = t(x, np.random.default_rng(0))
    prompt, state = tokenizer.calls[-1]
    assert prompt == x["prompt"]
    np.testing.assert_allclose(state, norm.normalize(x["state"][:16], stats["state"]), atol=1e-6)
    assert ex["tokenized_prompt"].dtype == np.int32 and ex["tokenized_prompt_mask"].dtype == bool
    bad = _transform(stats, tokenizer, max_token_len=40)
    with pytest.raises(ValueError, match=r"expected shape \(40,\)"):
        bad(x, np.random.default_rng(0))


def test_tokenizer_factory_is_lazy_and_picklable(stats, tokenizer):
    import pickle

    made = []

    def factory():
        made.append(1)
        return tokenizer

    tok = tf.Tokenize(factory, max_len=48)
    assert not made
    tok({"prompt": "hi", "state": np.zeros(32, np.float32)})
    assert made == [1]
    clone = pickle.loads(pickle.dumps(tf.Tokenize(_module_factory, max_len=48)))
    assert clone._tok is None


def _module_factory():  # picklable by reference
    from tests.data.conftest import FakeTokenizer

    return FakeTokenizer()


def test_images_resize_missing_and_augment(src, stats):
    x = src[5]
    x["image_mask"]["left_wrist_0_rgb"] = np.bool_(False)
    del x["image"]["left_wrist_0_rgb"]
    plain = tf.Images((24, 24), augment=False)(x, np.random.default_rng(0))
    assert plain["image"]["base_0_rgb"].shape == (24, 24, 3)
    assert not plain["image_mask"]["left_wrist_0_rgb"] and np.all(plain["image"]["left_wrist_0_rgb"] == 0)
    aug = tf.Images((24, 24), augment=True)
    a = aug(x, np.random.default_rng(3))
    b = aug(x, np.random.default_rng(3))
    c = aug(x, np.random.default_rng(4))
    for slot in ("base_0_rgb", "right_wrist_0_rgb"):
        np.testing.assert_array_equal(a["image"][slot], b["image"][slot])
        assert not np.array_equal(a["image"][slot], c["image"][slot])
        assert not np.array_equal(a["image"][slot], plain["image"][slot])
    assert np.all(a["image"]["left_wrist_0_rgb"] == 0)  # missing cameras are never augmented


def test_clear_errors(src, stats, tokenizer):
    t = _transform(stats, tokenizer)
    x = dict(src[3])
    del x["actions"]
    with pytest.raises(KeyError, match="lacks key 'actions'"):
        t(x, np.random.default_rng(0))
    x = dict(src[3])
    x["label_kind"] = np.zeros(3, np.int32)
    with pytest.raises(ValueError, match=r"\['label_kind'\]: expected shape \(2,\), found \(3,\)"):
        t(x, np.random.default_rng(0))
    x = dict(src[3])
    x["image"] = dict(x["image"], base_0_rgb=np.zeros((8, 8), np.uint8))
    with pytest.raises(ValueError, match=r"image\['base_0_rgb'\]: expected shape \(h, w, 3\), found \(8, 8\)"):
        t(x, np.random.default_rng(0))
    ex = t(src[3], np.random.default_rng(0))
    ex["state"] = ex["state"][:16]
    with pytest.raises(spec_lib.BatchSpecError, match=r"\['state'\]: expected shape \(32,\), found \(16,\)"):
        spec_lib.check_example(ex, t.spec)
    ex = t(src[3], np.random.default_rng(0))
    del ex["rtc_offset"]
    with pytest.raises(spec_lib.BatchSpecError, match=r"lacks keys \['rtc_offset'\]"):
        spec_lib.check_example(ex, t.spec)


def test_flow_mask_rtc_prefix_and_padded_steps(dataset, stats, tokenizer):
    src = LeRobotSource(dataset, labels=labels_lib.ArrayLabels(random_labels(dataset.num_frames, seed=2)))
    i = int(np.nonzero(src.frames == 40)[0][0])  # episode 1 is [12, 72): 32 unpadded steps, 18 padded
    base = _transform(stats, tokenizer, flow_mask="action_dims", rtc_offset=20)
    both = _transform(stats, tokenizer, flow_mask="action_dims", rtc_offset=20, mask_rtc_prefix=True,
                      mask_padded_steps=True)  # fmt: skip
    a = base(src[i], np.random.default_rng(0))
    b = both(src[i], np.random.default_rng(0))
    assert a["flow_mask"][:, :16].min() == 1.0
    steps = np.arange(50)
    keep = (steps >= 20) & ~a["action_is_pad"]
    np.testing.assert_array_equal(b["flow_mask"], a["flow_mask"] * keep[:, None])
    assert a["action_is_pad"].sum() == 18 and keep.sum() == 12


@pytest.mark.parametrize("mode", ["delta", "absolute"])
def test_output_actions_inverts_the_pipeline(dataset, mode):
    """Raw absolute chunk -> source (mode) -> normalize -> output_actions gives the raw absolute chunk back."""
    st = norm.compute_norm_stats(dataset, action_mode=mode)
    src = LeRobotSource(dataset, action_mode=mode)
    absolute = LeRobotSource(dataset, action_mode="absolute")
    for i in (0, 33, 90):
        x = tf.Normalize(st)(tf.SelectRtcOffset(offset=0)(src[i], None))
        raw_state = src[i]["state"]
        back = tf.output_actions(x["actions"], raw_state, st, mode)
        np.testing.assert_allclose(back, absolute[i]["actions"], atol=2e-5)
    batch = np.stack([tf.Normalize(st)(tf.SelectRtcOffset(offset=0)(src[i], None))["actions"] for i in (1, 2)])
    states = np.stack([src[i]["state"] for i in (1, 2)])
    np.testing.assert_allclose(tf.output_actions(batch, states, st, mode),
                               np.stack([absolute[i]["actions"] for i in (1, 2)]), atol=2e-5)  # fmt: skip
