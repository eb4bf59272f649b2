"""Latent analysis on the tiny model with fake labeled batches: per-arm report against the metric functions applied
by hand, hidden-state RMS change (zero for an identical z, positive when removed / shuffled), t-SNE PNGs written."""

import jax
import numpy as np
import pytest

from amc_jax.data.loader import DataConfig
from amc_jax.data.loader import FakeSource
from amc_jax.eval import latent as lt
from amc_jax.eval import metrics as M
from amc_jax.eval.policy import InferenceConfig
from amc_jax.eval.policy import InferencePolicy
from tests.eval.conftest import FAST


def _batches(n_batches, b=4, seed=0):
    cfg = DataConfig(fake=True, image_size=(32, 32), max_token_len=96)
    src = FakeSource(cfg, seed=seed, vocab_size=512)
    out = []
    for k in range(n_batches):
        ex = [src[k * b + i] for i in range(b)]
        out.append({key: ({c: np.stack([e[key][c] for e in ex]) for c in ex[0][key]} if isinstance(ex[0][key], dict)
                          else np.stack([e[key] for e in ex])) for key in ex[0]})  # fmt: skip
    return out


@pytest.fixture(scope="module")
def policy(tiny):
    model, params, stats, tok = tiny
    return InferencePolicy(model, params, stats, tok, InferenceConfig(num_steps=2), compiler_options=FAST)


def test_report_matches_metrics():
    rng = np.random.default_rng(0)
    cb = rng.normal(size=(2, 13, 8))
    cb /= np.linalg.norm(cb, axis=-1, keepdims=True)
    kind = np.array([[1, 2], [1, 1], [2, 0], [2, 2], [3, 4]])
    w = np.zeros((5, 2, 13))
    w[0, 0, 3] = w[1, 0, 5] = w[1, 1, 0] = 1
    w[0, 1, [1, 4]] = [0.7, 0.3]
    w[2, 0, [2, 6]] = [0.4, 0.6]
    w[3, 0, [0, 8]] = [0.5, 0.5]
    w[3, 1, [9, 2]] = [0.9, 0.1]
    d = rng.normal(size=(5, 2, 8))
    rep = lt.latent_report(d, kind, w, cb)
    r = rep["right"]
    assert r["n_single"] == 2 and r["n_dual"] == 2
    assert r["nearest_code_acc"] == M.nearest_code_accuracy(d[[0, 1], 0], cb[0], np.array([3, 5]))
    tgt = np.stack([0.4 * cb[0, 2] + 0.6 * cb[0, 6], 0.5 * cb[0, 0] + 0.5 * cb[0, 8]])
    assert r["dual_angle_deg"] == pytest.approx(np.mean(M.angles_deg(d[[2, 3], 0], tgt)))
    assert r["top2_acc"] == M.top2_accuracy(d[[2, 3], 0], cb[0], np.array([[6, 2], [0, 8]]))
    # a direction exactly on its dual target: angle 0, top-2 = the two atoms
    d2 = d.copy()
    d2[0, 1] = 0.7 * cb[1, 1] + 0.3 * cb[1, 4]
    t3 = 0.9 * cb[1, 9] + 0.1 * cb[1, 2]
    want = M.angles_deg(d[3:4, 1], t3[None])[0] / 2  # row 0 contributes exactly 0 degrees
    assert lt.latent_report(d2, kind, w, cb)["left"]["dual_angle_deg"] == pytest.approx(want, abs=1e-5)
    assert rep["left"]["codebook_separation_deg"] == pytest.approx(M.codebook_separation_deg(cb[1]))


@pytest.mark.slow
def test_run_latent_outputs(policy, tmp_path):
    batches = _batches(3)
    res = lt.run_latent(policy, batches, tmp_path, rms_batches=batches[:1])
    assert res["n"] == 12
    for f in ("latent.md", "latent.json", "tsne_right.png", "tsne_left.png"):
        assert (tmp_path / f).stat().st_size > 100
    assert res["hidden_rms"]["removed_pct"] > 0 and res["hidden_rms"]["shuffled_pct"] > 0
    # d_M on the sphere, codebooks normalized
    data = lt.collect(policy, batches)
    np.testing.assert_allclose(np.linalg.norm(data["d"], axis=-1), 1.0, atol=1e-5)
    assert data["d"].shape == (12, 2, policy.model.config.amc_latent_dim)
    with pytest.raises(ValueError, match="at least 2"):
        one = {k: ({c: x[:1] for c, x in v.items()} if isinstance(v, dict) else v[:1]) for k, v in batches[0].items()}
        lt.hidden_rms_change(policy, one, jax.random.key(0))


def test_latent_and_force_protocols_refuse_baselines(tmp_path):
    """Called directly (not through the CLI), both protocols name the problem instead of failing inside jit."""
    from amc_jax.eval.force_ablation import run_force_ablation
    from amc_jax.eval.latent import run_latent
    from amc_jax.eval.policy import InferencePolicy

    class Baseline:
        route = "plain"
        require_amc = InferencePolicy.require_amc

    with pytest.raises(ValueError, match="latent analysis needs the AMC latent z_M.*route 'plain'"):
        run_latent(Baseline(), [], tmp_path)
    with pytest.raises(ValueError, match="force-route ablation needs the AMC latent z_M.*route 'plain'"):
        run_force_ablation(Baseline(), None, [], tmp_path)


def test_direction_records_rebuild_the_report():
    """Per-sample records (hit, angle) summarized give exactly latent_report's numbers on the same arrays."""
    rng = np.random.default_rng(1)
    cb = rng.normal(size=(2, 13, 8))
    cb /= np.linalg.norm(cb, axis=-1, keepdims=True)
    n = 40
    kind = rng.integers(0, 5, size=(n, 2))
    w = np.zeros((n, 2, 13))
    for i in range(n):
        for a in range(2):
            picks = rng.choice(12, size=2, replace=False)
            w[i, a, picks] = [0.7, 0.3] if kind[i, a] == 2 else [1.0, 0.0]
    d = rng.normal(size=(n, 2, 8))
    d[:10, 0] = cb[0, np.argmax(w[:10, 0], -1)] + 0.01 * rng.normal(size=(10, 8))  # some exact hits
    data = {"d": d, "label_kind": kind, "label_weights": w, "frame_index": np.arange(100, 100 + n)}
    recs = lt.direction_records(data, cb)
    head = {"codebook_separation_deg": {"right": M.codebook_separation_deg(cb[0]),
                                        "left": M.codebook_separation_deg(cb[1])}}  # fmt: skip
    got = lt.summarize(head, recs)["per_arm"]
    want = lt.latent_report(d, kind, w, cb)
    for arm in ("right", "left"):
        for key, v in want[arm].items():
            assert got[arm][key] == pytest.approx(v), (arm, key)
        k = round(want[arm]["nearest_code_acc"] * want[arm]["n_single"])
        from scipy import stats as sps

        ref = sps.binomtest(k, want[arm]["n_single"]).proportion_ci(method="wilson")
        assert got[arm]["nearest_code_acc_ci"] == [pytest.approx(ref.low), pytest.approx(ref.high)]
    # a selection keeps exactly the chosen (frame, arm) entries
    sel = {(0, "single"): [100, 101, 102], (1, "dual"): [int(f) for f in data["frame_index"][kind[:, 1] == 2][:2]]}
    sub = lt.direction_records(data, cb, sel)
    assert {(r["arm"], r["kind"], r["frame"]) for r in sub} == {("right", "single", f) for f in (100, 101, 102)
                                                                if kind[f - 100, 0] == 1} | {
        ("left", "dual", f) for f in sel[(1, "dual")]}  # fmt: skip


def test_balanced_and_domain_selection():
    from amc_jax.eval import samples as S

    rng = np.random.default_rng(0)
    kind = rng.integers(0, 5, size=(500, 2))
    chosen, avail = S.balanced_selection(kind, per_kind=40, seed=3)
    for (arm, name), idx in chosen.items():
        code = S.KINDS[name]
        assert avail[(arm, name)] == int(np.sum(kind[:, arm] == code))
        assert len(idx) == min(40, avail[(arm, name)]) and len(set(idx.tolist())) == len(idx)
        assert np.all(kind[idx, arm] == code)
    again, _ = S.balanced_selection(kind, per_kind=40, seed=3)
    assert all(np.array_equal(chosen[k], again[k]) for k in chosen)
    # fewer than asked: everything, and the count says so
    few, avail_few = S.balanced_selection(kind[:30], per_kind=900)
    assert all(len(few[k]) == avail_few[k] < 900 for k in few)
    fams = np.array(["fruit"] * 50 + ["plug"] * 10 + ["atomic"] * 40, dtype=object)
    dom = S.domain_selection(fams, ("fruit", "plug", "vase"), 32, seed=1)
    assert len(dom["fruit"]) == 32 and len(dom["plug"]) == 10 and len(dom["vase"]) == 0
    assert np.all(fams[dom["fruit"]] == "fruit")
    with pytest.raises(ValueError, match="per_kind"):
        S.balanced_selection(kind, 0)


@pytest.mark.slow
def test_run_on_dataset_reads_only_heldout_episodes(policy, tmp_path):
    """The analysis on a dataset: only held-out frames, balanced per arm, per-domain mechanism samples, and the
    written tables equal the summary of the written records."""
    from amc_jax.eval import records
    from tests.data.conftest import MemoryDataset

    ds = MemoryDataset([30, 24, 20, 20, 20], ["train", "heldout", "heldout", "heldout", "heldout"],
                       ["atomic", "atomic", "fruit", "plug", "vase"])  # fmt: skip
    rng = np.random.default_rng(0)
    n = ds.num_frames
    kind = rng.integers(0, 3, size=(n, 2)).astype(np.int32)
    w = np.zeros((n, 2, 13), np.float32)
    atoms = np.full((n, 2, 2), -1, np.int32)
    for i in range(n):
        for a in range(2):
            if kind[i, a]:
                p = rng.choice(12, size=2, replace=False)
                w[i, a, p] = [0.6, 0.4] if kind[i, a] == 2 else [1.0, 0.0]
                atoms[i, a] = p if kind[i, a] == 2 else [p[0], -1]
    (tmp_path / "amc_labels").mkdir()
    np.savez(tmp_path / "amc_labels" / "labels.npz", label_kind=kind, label_weights=w, label_atoms=atoms)
    cfg = DataConfig(dataset="/nonexistent", labels=str(tmp_path), image_size=(32, 32), max_token_len=96,
                     normalize_wrench=False, read_threads=1)  # fmt: skip
    out = tmp_path / "out"
    res = lt.run_on_dataset(policy, cfg, out, per_kind=6, per_domain=3, batch_size=8, dataset=ds)
    head, recs = records.read_records(out, "latent")
    held = set(range(30, n))
    assert head["split"] == "heldout" and head["episodes"] == 4
    dirs = [r for r in recs if r["record"] == "direction"]
    assert all(r["frame"] in held for r in recs)
    for a, arm in enumerate(("right", "left")):
        for name, code in (("single", 1), ("dual", 2)):
            got = [r for r in dirs if r["arm"] == arm and r["kind"] == name]
            assert len(got) == min(6, int(np.sum(kind[30:, a] == code))) == res["per_arm"][arm][f"n_{name}"]
            assert all(kind[r["frame"], a] == code for r in got)
    mech = [r for r in recs if r["record"] == "mechanism"]
    assert sorted({r["domain"] for r in mech}) == ["fruit", "plug", "vase"] and len(mech) == 9
    assert all(r["family"] == r["domain"] for r in mech)
    assert (out / "latent.md").read_text() == lt.markdown(lt.summarize(head, recs), head)
    # the family breakdown is counted in the held-out episodes the records name (one episode per family here)
    import json

    fam = json.loads((out / "latent.json").read_text())["by_family"]
    for arm in ("right", "left"):
        single = [r for r in dirs if r["arm"] == arm and r["kind"] == "single"]
        assert {f: c["n"] for f, c in fam[arm].items() if f != "task episodes"} == {
            f: sum(r["family"] == f for r in single) for f in {r["family"] for r in single}
        }
        assert all(c["episodes"] == 1 for f, c in fam[arm].items() if f != "task episodes")
    assert "#### By episode family" in (out / "latent.md").read_text()
    with pytest.raises(ValueError, match="heldout-episodes"):
        lt.run_on_dataset(policy, cfg.replace(labels=None), out, dataset=MemoryDataset([10], ["train"], ["atomic"]))
