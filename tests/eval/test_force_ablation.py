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
    for f in ("force_ablation.md", "force_ablation.json", "force_ablation.png", "records.jsonl.gz"):
        assert (tmp_path / f).exists()
    # the table is rebuilt from the per-example records, and equals the RMSE of the raw suffix errors
    from amc_jax.eval import metrics as M
    from amc_jax.eval import records

    head, recs = records.read_records(tmp_path, "force")
    assert fa.summarize(head, recs) == res and len(recs) == 4
    import jax

    run_noise = jax.random.normal(jax.random.fold_in(jax.random.key(0), 0), np.shape(b1["actions"]))  # seed 0, batch 0
    forces = (b1["wrench_slow"], b1["wrench_fast"], b1["fast_valid"])
    j_m, t_m = fa.suffix_errors(pol, robot, b1, fa.regenerate(pol, b1, forces, run_noise))
    assert recs[1]["joint_mse"]["matched"] == pytest.approx(float(M.suffix_mse(j_m, b1["rtc_offset"])[1]))
    j_d, _ = fa.suffix_errors(pol, robot, b1, fa.regenerate(pol, b1, None, run_noise))
    assert rows["disabled"]["joint_rad"] == pytest.approx(M.suffix_weighted_rmse(j_d, b1["rtc_offset"]))
    assert rows["matched"]["tcp_mm"] == pytest.approx(M.suffix_weighted_rmse(t_m, b1["rtc_offset"]), rel=1e-6)
    pm = {(p["better"], p["than"]): p for p in res["paired"]}["matched", "disabled"]["joint"]
    wins = sum(r["joint_mse"]["matched"] < r["joint_mse"]["disabled"] for r in recs)
    losses = sum(r["joint_mse"]["matched"] > r["joint_mse"]["disabled"] for r in recs)
    assert (pm["wins"], pm["losses"], pm["ties"]) == (wins, losses, 4 - wins - losses)
    # identical histories: matched and shifted tie on every example
    same = {(p["better"], p["than"]): p for p in res2["paired"]}["matched", "shifted"]["joint"]
    assert same["ties"] == 4 and same["p"] == 1.0
    with pytest.raises(ValueError, match="same RTC offsets"):
        fa.run_force_ablation(pol, robot, [(b1, b2)], tmp_path)


def test_ablation_examples_shift_half_an_episode():
    from amc_jax.data import norm
    from amc_jax.data.loader import DataConfig
    from tests.data.conftest import FakeTokenizer
    from tests.data.conftest import MemoryDataset

    ds = MemoryDataset([40, 30, 20], ["train", "train", "train"], ["plug", "vase", "atomic"])
    stats = norm.compute_norm_stats(ds)
    cfg = DataConfig(dataset="/nonexistent", labels=None, image_size=(16, 16), max_token_len=48, normalize_wrench=False,
                     read_threads=1)  # fmt: skip
    pairs = list(fa.ablation_examples(cfg, stats, FakeTokenizer(48), num_examples=10, batch_size=4, dataset=ds))
    assert [len(b["rtc_offset"]) for b, _ in pairs] == [4, 4, 2]
    offs = np.concatenate([b["rtc_offset"] for b, _ in pairs])
    np.testing.assert_array_equal(offs, [0, 10, 20, 30, 40] * 2)  # offsets cycle
    for b, s in pairs:
        np.testing.assert_array_equal(b["rtc_offset"], s["rtc_offset"])
        for f, g, ws in zip(b["frame_index"], s["frame_index"], s["wrench_slow"]):
            assert f < 70  # plug / vase episodes only
            a, n = (0, 40) if f < 40 else (40, 30)
            assert g == a + (f - a + n // 2) % n  # same episode, half its length away
            # the newest slow sample is the shifted frame's (wrench code 1000 f + 100 k + 10 arm + c)
            assert ws[0, -1, 0] == pytest.approx(1000 * g + 300)
