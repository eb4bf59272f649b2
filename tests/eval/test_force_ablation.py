"""Force ablation on the tiny model with fake batches: the recorded prefix is kept exactly (zero error there), the
recording itself scores zero, identical histories give identical rows, the route changes the suffix, outputs exist."""

import numpy as np
import pytest

from amc_jax.eval import force_ablation as fa
from amc_jax.eval.policy import InferenceConfig
from amc_jax.eval.policy import InferencePolicy
from amc_jax.kinematics import Robot
from tests.eval.conftest import FAST
from tests.eval.test_latent import _batches


@pytest.fixture(scope="module")
def setup(tiny):
    model, params, stats, tok = tiny
    pol = InferencePolicy(model, params, stats, tok, InferenceConfig(num_steps=2), compiler_options=FAST)
    return pol, Robot.builtin()


@pytest.mark.slow
def test_force_ablation(setup, tmp_path):
    pol, robot = setup
    b1, b2 = _batches(2, b=4, seed=3)
    b1 = dict(b1, rtc_offset=np.array([0, 10, 20, 40], np.int32))
    shifted = dict(b2, rtc_offset=b1["rtc_offset"])
    # the recording scores zero
    j, t = fa.suffix_errors(pol, robot, b1, np.asarray(b1["actions"]))
    np.testing.assert_allclose(j, 0, atol=1e-5)
    np.testing.assert_allclose(t, 0, atol=1e-3)
    noise = np.random.default_rng(0).normal(size=b1["actions"].shape).astype(np.float32)
    x_m = fa.regenerate(pol, b1, (b1["wrench_slow"], b1["wrench_fast"], b1["fast_valid"]), noise)
    x_d = fa.regenerate(pol, b1, None, noise)
    for k, o in enumerate(b1["rtc_offset"]):
        np.testing.assert_array_equal(x_m[k, :o], b1["actions"][k, :o])  # the executed prefix is the recording
    j, _ = fa.suffix_errors(pol, robot, b1, x_m)
    assert np.abs(j[1, :10]).max() < 1e-5 and np.abs(j[1, 10:]).max() > 1e-4
    assert not np.allclose(x_m, x_d)  # the force route acts
    res = fa.run_force_ablation(pol, robot, [(b1, shifted)], tmp_path)
    rows = {r["condition"]: r for r in res["table"]}
    assert set(rows) == set(fa.CONDITIONS) and res["n"] == 4
    assert all(np.isfinite(r["joint_rad"]) and r["joint_rad"] > 0 for r in rows.values())
    # shifted == matched when the "shifted" history is the example's own
    res2 = fa.run_force_ablation(pol, robot, [(b1, b1)], tmp_path / "same")
    r2 = {r["condition"]: r for r in res2["table"]}
    assert r2["shifted"] == {**r2["matched"], "condition": "shifted"}
    assert r2["matched"] == rows["matched"]
    for f in ("force_ablation.md", "force_ablation.json", "force_ablation.png"):
        assert (tmp_path / f).exists()
    with pytest.raises(ValueError, match="same RTC offsets"):
        fa.run_force_ablation(pol, robot, [(b1, b2)], tmp_path)
