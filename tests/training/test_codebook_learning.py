"""The codebooks are learned in z_T (SPEC section 3: small init, so the optimizer moves them), and the checkpoint
records their initial value so the separation can be reported beside it.

Why a cosine bound says "learned": Adam's bias-corrected step |m_t / sqrt(v_t)| per coordinate is at most C (Cauchy-
Schwarz over the two moment sums; C ~ 1.17 for b1 0.9, b2 0.95), so N updates at rates lr_t move a code of Z
coordinates by at most r = C * sum(lr_t) * sqrt(Z) in norm, and its cosine to the draw e_0 stays above
sqrt(1 - (r / |e_0|)^2). The test computes that floor for the same draw scaled to the earlier std 1.0 (above 0.99 for
the quickstart's 120 z_T updates: such a codebook cannot be learned, as the grounding probe saw, cosine 0.9998 after
600 updates) and requires every code of the std-0.02 run to end below it (COS_BOUND).
"""

from __future__ import annotations

import numpy as np
import pytest

from amc_jax import atoms

COS_BOUND = 0.99
STEPS = 120  # the quickstart's z_T when the bound was found (batch 8, 1e-3)


def _dataset(root):
    """A LeRobot folder of random-walk states whose FK-style labels cycle through every atom of both arms (single
    one-hot labels, so z_T's label prompts name every atom), with its label sidecar and norm stats."""
    from amc_jax import lerobot
    from amc_jax.data import compute_norm_stats
    from amc_jax.data.validate import _builtin_limits

    lim = _builtin_limits()  # the loader rejects states outside the built-in robot's joint limits
    lo, hi = lim.lo + 0.05, lim.hi - 0.05
    rng = np.random.default_rng(0)
    eps = []
    for _ in range(4):
        n = 60
        walk = np.cumsum(rng.normal(0, 0.02, (n, 16)), 0)
        state = np.clip((lo + hi) / 2 + walk, lo, hi).astype(np.float32)
        frames = {
            "observation.state": state,
            "action": np.pad(state + 0.01, ((0, 0), (0, 16))).astype(np.float32),
            "observation.wrench": rng.normal(0, 1, (n, 4, 2, 6)).astype(np.float32),
        }
        eps.append(lerobot.EpisodeData(frames=frames, task="perform the atomic motion", subtasks=["x"] * n,
                                       split="train", meta={"family": "atomic"}))  # fmt: skip
    lerobot.write_dataset(root, eps, image_mode="png")
    n = 4 * 60
    f = np.arange(n)
    atom = np.stack([f % atoms.NUM_ATOMS, (f // 7 + 5) % atoms.NUM_ATOMS], axis=1)  # (N, 2) [right, left]
    kind = np.where(atom == atoms.HOLD, 4, 1).astype(np.int32)
    weights = np.zeros((n, 2, atoms.NUM_ATOMS), np.float32)
    np.put_along_axis(weights, atom[..., None], 1.0, axis=-1)
    label_atoms = np.stack([atom, np.full_like(atom, -1)], axis=-1).astype(np.int32)
    (root / "amc_labels").mkdir()
    np.savez(root / "amc_labels" / "labels.npz", label_kind=kind, label_weights=weights, label_atoms=label_atoms)
    compute_norm_stats(lerobot.LeRobotDataset(str(root)), splits=("train",), progress=False).save(
        root / "amc_norm_stats.json"
    )


@pytest.mark.long  # about 75 s of z_T updates: CI's second stage
def test_zt_moves_every_code_and_records_the_initial_codebook(tmp_path):
    from amc_jax.config import load_config
    from amc_jax.eval.latent import latent_report
    from amc_jax.nn.amc import AMCConfig
    from amc_jax.train import train
    from amc_jax.training import optim
    from amc_jax.training.checkpoints import load_assets
    from amc_jax.training.codebook_record import ASSET_KEY
    from amc_jax.training.codebook_record import codebook_of
    from amc_jax.training.codebook_record import initial_codebook

    assert AMCConfig().codebook_init_std == AMCConfig().query_init_std == 0.02  # the authors' scale
    root = tmp_path / "ds"
    _dataset(root)
    # batch 8 at 1e-3: the bound below is for this schedule (the tiny z_T config trains batch 32 at 3e-3)
    cfg = load_config(f"configs/zt.py:tiny,dataset={root},steps={STEPS},batch=8",
                      ["progress=false", "tensorboard=false", f"save_interval={STEPS}", "peak_lr=1e-3",
                       "min_lr=1e-4"])  # fmt: skip
    res = train(cfg, tmp_path / "zt")
    _, assets = load_assets(tmp_path / "zt")
    raw = np.asarray(assets[ASSET_KEY], np.float64)  # the codebook as drawn by the loop's init
    assert abs(float(np.std(raw)) - 0.02) < 0.004
    init = initial_codebook(assets)
    learned = codebook_of(res.state.params)
    unit = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)  # noqa: E731
    cos = np.sum(init * unit(learned), axis=-1)  # (2, 13)

    # the floor an std-1.0 draw could not get below in these updates (module docstring)
    lr = optim.make_schedule(cfg.schedule)
    sum_lr = sum(float(lr(t)) for t in range(STEPS))
    oc = cfg.optim
    c = max(_adam_step_bound(oc.b1, oc.b2, t) for t in range(1, STEPS + 1))
    assert 1.0 <= c < 1.3
    r = c * sum_lr * np.sqrt(raw.shape[-1])
    floor = np.sqrt(1.0 - np.minimum(r / np.linalg.norm(raw / 0.02, axis=-1), 1.0) ** 2)
    assert floor.min() > COS_BOUND
    assert np.all(cos < COS_BOUND), np.round(cos, 3)

    # the latent report puts the learned separation beside the initial one
    rep = latent_report(np.zeros((0, 2, learned.shape[-1])), np.zeros((0, 2), int), np.zeros((0, 2, 13)),
                        unit(learned), init)  # fmt: skip
    for a, arm in enumerate(atoms.ARMS):
        assert rep[arm]["codebook_cos_to_init_max"] == pytest.approx(float(cos[a].max()), abs=1e-6)
        assert rep[arm]["codebook_separation_init_deg"] != pytest.approx(rep[arm]["codebook_separation_deg"])


def _adam_step_bound(b1: float, b2: float, t: int) -> float:
    """max |m_hat_t / sqrt(v_hat_t)| over gradient sequences: sqrt(sum_i a_i^2 / b_i) (Cauchy-Schwarz) with a_i, b_i
    the bias-corrected weights of g_i in the first and second moment at step t."""
    k = np.arange(t)
    a = (1 - b1) * b1**k / (1 - b1**t)
    b = (1 - b2) * b2**k / (1 - b2**t)
    return float(np.sqrt(np.sum(a**2 / b)))


def test_record_and_carry_rules():
    from amc_jax.training import codebook_record as cr

    cb = np.arange(2 * 13 * 4, dtype=np.float32).reshape(2, 13, 4) + 1.0
    params = {"amc": {"codebook": cb, "queries": np.zeros(3)}}
    base = {"config": {}}
    rec = cr.record(base, params)
    assert np.array_equal(np.asarray(rec[cr.ASSET_KEY], np.float32), cb) and cr.ASSET_KEY not in base
    assert cr.record(base, params, init_from={"amc/codebook": cb}) == base  # loaded, not drawn: nothing recorded
    assert cr.record(base, {"force": {}}) == base and cr.record(None, params) is None
    assert cr.record(rec, {"amc": {"codebook": cb * 0 + 7}})[cr.ASSET_KEY] == rec[cr.ASSET_KEY]  # first record wins
    assert cr.carry(base, rec)[cr.ASSET_KEY] == rec[cr.ASSET_KEY] and cr.carry(base, None) == base
    unit = cr.initial_codebook(rec)
    np.testing.assert_allclose(np.linalg.norm(unit, axis=-1), 1.0)
    assert cr.initial_codebook(base) is None
    with pytest.raises(ValueError, match="codebook_init"):
        cr.initial_codebook({cr.ASSET_KEY: [[1.0, 2.0]]})


def test_codebook_change_against_brute_force():
    from amc_jax.eval.metrics import codebook_change
    from amc_jax.typing import unchecked

    rng = np.random.default_rng(1)
    a = rng.normal(size=(13, 8))
    b = a + rng.normal(scale=0.5, size=(13, 8))
    out = codebook_change(a, 3.0 * b)  # row scale is irrelevant
    ua, ub = (x / np.linalg.norm(x, axis=1, keepdims=True) for x in (a, b))
    cos = [float(ua[i] @ ub[i]) for i in range(13)]
    sep = lambda u: np.mean([np.degrees(np.arccos(np.clip(u[i] @ u[j], -1, 1)))  # noqa: E731
                             for i in range(13) for j in range(i + 1, 13)])  # fmt: skip
    assert out["cos_to_init_max"] == pytest.approx(max(cos)) and out["cos_to_init_mean"] == pytest.approx(np.mean(cos))
    assert out["separation_init_deg"] == pytest.approx(sep(ua)) and out["separation_deg"] == pytest.approx(sep(ub))
    with unchecked(), pytest.raises(ValueError, match="one shape"):  # the function's own error, not the hook's
        codebook_change(a, b[:5])
