"""InferencePolicy and RTCRunner on the tiny model: the cached-prefix Euler sampler equals AMCPolicy.sample_actions,
outputs are absolute targets (delta inverse), the RTC prefix stays bit-identical, z_exec is recomputed from the fixed
z_M (no accumulation), the same noise is reused within a cycle, and bad inputs fail clearly."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax.data.norm import normalize
from amc_jax.data.norm import unnormalize
from amc_jax.eval.policy import InferenceConfig
from amc_jax.eval.policy import InferencePolicy
from amc_jax.eval.policy import RTCRunner
from amc_jax.eval.policy import WrenchHistory
from tests.eval.conftest import FAST
from tests.eval.conftest import fake_obs


@pytest.fixture(scope="module")
def policy(tiny):
    model, params, stats, tok = tiny
    return InferencePolicy(model, params, stats, tok, InferenceConfig(action_mode="delta", num_steps=3),
                           compiler_options=FAST)  # fmt: skip


def _history(rng, n):
    h = WrenchHistory()
    for _ in range(n):
        h.append(fake_obs(rng, wrench=True))
    return h


def test_sampler_matches_sample_actions(policy, tiny):
    model, params, _, _ = tiny
    rng = np.random.default_rng(0)
    obs, _ = policy.observation([fake_obs(rng)], ["move the right arm up"])
    noise = policy.noise(jax.random.key(3), 1)
    prefix, z_m = policy.encode_fn(params, obs)
    rp = jax.random.normal(jax.random.key(5), noise.shape)

    @functools.partial(jax.jit, compiler_options=FAST)
    def ref(rp, off):  # the model's own sampler: re-encodes, RTC clamp and offset inside
        return model.apply({"params": params}, None, obs, num_steps=3, noise=noise, rtc_prefix=rp, rtc_offset=off,
                           method="sample_actions")  # fmt: skip

    for off in (0, 30):
        off = jnp.array([off], jnp.int32)
        ours = policy.sample_fn(params, prefix, z_m, noise, rp, off)
        np.testing.assert_allclose(np.asarray(ours), np.asarray(ref(rp, off)), atol=2e-5)


def test_infer_outputs_absolute_targets(policy, tiny):
    model, params, stats, _ = tiny
    rng = np.random.default_rng(1)
    o = fake_obs(rng)
    noise = policy.noise(jax.random.key(0), 1)[0]
    out, x = policy.infer_batch([o], ["move the left arm down"], noise=noise, return_model_space=True)
    assert out.shape == (1, 50, 16) and np.all(np.isfinite(out))
    raw = np.asarray(unnormalize(x[0], stats["actions"]))[:, :16]
    arm = np.r_[0:7, 8:15]
    np.testing.assert_allclose(out[0][:, arm], raw[:, arm] + o["state"][arm], atol=1e-5)
    np.testing.assert_allclose(out[0][:, [7, 15]], raw[:, [7, 15]], atol=1e-6)  # grippers stay absolute
    # infer == infer_batch row, and noise decides the sample
    np.testing.assert_array_equal(policy.infer(o, "move the left arm down", noise=noise), out[0])
    other = policy.infer(o, "move the left arm down", noise=policy.noise(jax.random.key(1), 1)[0])
    assert not np.allclose(other, out[0])
    # the prompt changes the sample (open cross-attention)
    assert not np.allclose(policy.infer(o, "move the left arm up", noise=noise), out[0])


def test_observation_layout(policy, tiny):
    _, _, stats, tok = tiny
    rng = np.random.default_rng(2)
    o = fake_obs(rng)
    del o["images"]["left_wrist"]
    obs, raw = policy.observation([o], ["hold"])
    assert obs.image_masks["left_wrist_0_rgb"].tolist() == [False]
    assert obs.image_masks["base_0_rgb"].tolist() == [True]
    np.testing.assert_allclose(np.asarray(obs.state)[0, :16], normalize(o["state"], stats["state"]), atol=1e-6)
    assert np.all(np.asarray(obs.state)[0, 16:] == 0)
    t, m = tok.tokenize("hold", np.asarray(normalize(o["state"], stats["state"])))
    np.testing.assert_array_equal(np.asarray(obs.tokenized_prompt)[0], t)


def test_bad_inputs(policy):
    rng = np.random.default_rng(3)
    o = fake_obs(rng)
    with pytest.raises(ValueError, match="noise or rng"):
        policy.infer(o, "x")
    with pytest.raises(ValueError, match="noise must be"):
        policy.infer(o, "x", noise=np.zeros((10, 32)))
    bad = dict(o, images={"top": o["images"]["base"]})
    with pytest.raises(KeyError, match="unknown camera 'top'"):
        policy.infer(bad, "x", noise=np.zeros((50, 32)))
    with pytest.raises(ValueError, match="uint8"):
        policy.infer(dict(o, images={"base": o["images"]["base"].astype(np.float32)}), "x", noise=np.zeros((50, 32)))
    with pytest.raises(ValueError, match="finite"):
        policy.infer(dict(o, state=np.full(16, np.nan)), "x", noise=np.zeros((50, 32)))
    with pytest.raises(ValueError, match="rtc_offsets"):
        InferenceConfig(rtc_offsets=(10, 20))


@pytest.mark.slow
def test_rtc_prefix_bit_identical_and_no_accumulation(policy, tiny):
    model, params, _, _ = tiny
    rng = np.random.default_rng(4)
    hist = _history(rng, 5)  # anchor = frame 4
    o = fake_obs(rng)
    runner = RTCRunner(policy)
    first = runner.start(o, "move the right arm forward", hist, noise=policy.noise(jax.random.key(9), 1))
    z_m = np.asarray(runner.z_m)
    noise0 = np.asarray(runner._cycle["noise"])
    prev_model = runner.committed
    prev_abs = first
    z_execs = []
    for off in (10, 20, 30, 40):
        for _ in range(10):
            hist.append(fake_obs(rng))
        out = runner.update(off, hist)
        cur = runner.committed
        # the executed prefix is the committed chunk, bit for bit, in model space and in robot space
        np.testing.assert_array_equal(cur[:, :off], prev_model[:, :off])
        np.testing.assert_array_equal(out[:off], prev_abs[:off])
        assert not np.allclose(cur[:, off:], prev_model[:, off:])  # the suffix was regenerated
        np.testing.assert_array_equal(np.asarray(runner.z_m), z_m)  # z_M fixed over the horizon
        np.testing.assert_array_equal(np.asarray(runner._cycle["noise"]), noise0)  # same noise within the cycle
        # z_exec = S(z_M, z_F) from the nominal z_M with the newest wrench, never from the previous z_exec
        win = hist.windows(4, off, policy.slow_samples, policy.fast_samples, policy.channels > 6)
        s, f, v = policy.force_inputs([win])
        ref = model.apply({"params": params}, jnp.asarray(z_m), s, f, v, jnp.array([off]), method="force_correct")[1]
        np.testing.assert_allclose(np.asarray(runner._cycle["z_exec"]), np.asarray(ref), atol=1e-6)
        acc = model.apply({"params": params}, runner._cycle["z_exec"], s, f, v, jnp.array([off]),
                          method="force_correct")[1]  # fmt: skip
        assert not np.allclose(np.asarray(acc), np.asarray(ref), atol=1e-4)  # accumulating would differ
        z_execs.append(np.asarray(ref))
        prev_model, prev_abs = cur, out
    assert not np.allclose(z_execs[0], z_m, atol=1e-4)  # the force route is active in this fixture
    with pytest.raises(ValueError, match="increase"):
        runner.update(20, hist)
    with pytest.raises(ValueError, match="one of"):
        runner.update(15, hist)


def test_rtc_force_off_uses_z_m(tiny):
    model, params, stats, tok = tiny
    pol = InferencePolicy(model, params, stats, tok, InferenceConfig(num_steps=2, use_force=False),
                          compiler_options=FAST)  # fmt: skip
    rng = np.random.default_rng(5)
    runner = RTCRunner(pol)
    runner.start(fake_obs(rng), "move the left arm up", noise=pol.noise(jax.random.key(0), 1))
    runner.update(10)
    with pytest.raises(RuntimeError, match="before start"):
        RTCRunner(pol).update(10)


def test_wrench_history_windows_match_training_layout():
    rng = np.random.default_rng(6)
    h = _history(rng, 40)
    slow, vs, fast, vf = h.windows(29, 10)
    assert slow.shape == (2, 120, 22) and fast.shape == (2, 40, 22)
    # slow: the newest sample of the anchor frame sits in the last slot, arm 0 = right
    np.testing.assert_array_equal(slow[0, -1, :6], h.wrench[29][3, 0])
    np.testing.assert_array_equal(slow[1, -4, :6], h.wrench[29][0, 1])
    np.testing.assert_array_equal(slow[0, -1, 6:], h.states[29])
    assert vs.all()
    # fast at offset 10: frames 30..39, all post-anchor
    assert vf.all() and np.array_equal(fast[0, -1, :6], h.wrench[39][3, 0])
    with pytest.raises(ValueError, match="needs frames"):
        h.windows(30, 10)
    slow, vs, fast, vf = h.windows(5, 0)
    assert not vf.any() and vs[0].sum() == 6 * 4  # frames 0..5 exist before the anchor
    slow, vs, fast, vf = h.windows(5, 2)
    assert vf[0].sum() == 8  # two post-anchor frames
