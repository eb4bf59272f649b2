"""The opt-in fast path (`amc_jax.eval.fast`) equals the reference `InferencePolicy` / `RTCRunner` on the tiny AMC
policy: the one-call chunk (vision, prefix, force at offset 0, Euler, un-normalization) and the force fast loop
(B2 adapter + suffix regeneration on the cached prefix) at every RTC offset, float32 KV exactly (float tolerance),
bf16 KV within bf16 tolerance; the committed prefix stays bit-identical."""

import jax
import numpy as np
import pytest

from amc_jax.eval.policy import InferenceConfig
from amc_jax.eval.policy import InferencePolicy
from amc_jax.eval.policy import RTCRunner
from amc_jax.eval.policy import WrenchHistory
from tests.eval.conftest import FAST
from tests.eval.conftest import fake_obs

EXACT = dict(layers="loop", kv_dtype=None)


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


def _bf16_close(a, b, rel=3e-2):
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    assert np.max(np.abs(a - b)) <= rel * max(1.0, float(np.max(np.abs(b)))), np.max(np.abs(a - b))


def test_chunk_equals_infer_batch(policy):
    rng = np.random.default_rng(0)
    obs = [fake_obs(rng), fake_obs(rng)]
    prompts = ["move the right arm up", "move the left arm down"]
    hist = _history(rng, 6)
    fw = [hist.windows(5, 0, policy.slow_samples, policy.fast_samples, policy.channels > 6)] * 2
    noise = policy.noise(jax.random.key(3), 2)
    for windows in (None, fw):
        ref, ref_x = policy.infer_batch(obs, prompts, noise=noise, force_windows=windows, return_model_space=True)
        out, x = policy.fast(**EXACT).infer_batch(obs, prompts, noise=noise, force_windows=windows,
                                                  return_model_space=True)  # fmt: skip
        np.testing.assert_allclose(x, ref_x, atol=2e-5)
        np.testing.assert_allclose(out, ref, atol=2e-5)
        _bf16_close(policy.fast().infer_batch(obs, prompts, noise=noise, force_windows=windows), ref)
    assert policy.fast(**EXACT) is policy.fast(**EXACT)  # built once per option set


@pytest.mark.parametrize("options", [EXACT, {}], ids=["f32kv", "bf16kv"])
def test_rtc_update_equals_rtc_runner(policy, options):
    rng = np.random.default_rng(4)
    hist = _history(rng, 5)  # anchor = frame 4
    o = fake_obs(rng)
    noise = policy.noise(jax.random.key(9), 1)
    ref_runner, fast_runner = RTCRunner(policy), policy.fast_runner(**options)
    ref0 = ref_runner.start(o, "move the right arm forward", hist, noise=noise)
    out0 = fast_runner.start(o, "move the right arm forward", hist, noise=noise)
    close = (lambda a, b: np.testing.assert_allclose(a, b, atol=2e-5)) if options else _bf16_close
    close(out0, ref0)
    for off in (10, 20, 30, 40):
        for _ in range(10):
            hist.append(fake_obs(rng))
        prev = fast_runner.committed
        ref, out = ref_runner.update(off, hist), fast_runner.update(off, hist)
        close(out, ref)
        close(fast_runner.committed, ref_runner.committed)
        np.testing.assert_array_equal(fast_runner.committed[:, :off], prev[:, :off])  # executed steps held exactly
    with pytest.raises(ValueError, match="increase"):
        fast_runner.update(20, hist)


def test_fast_refuses_what_it_does_not_cover(tiny):
    model, params, stats, tok = tiny
    pol = InferencePolicy(model, params, stats, tok, InferenceConfig(num_steps=2, use_force=False),
                          compiler_options=FAST)  # fmt: skip
    runner = pol.fast_runner()
    with pytest.raises(RuntimeError, match="before start"):
        runner.update(10)
    runner.start(fake_obs(np.random.default_rng(1)), "hold", noise=pol.noise(jax.random.key(0), 1))
    assert np.all(np.isfinite(runner.update(10)))  # no history needed with the force route off
