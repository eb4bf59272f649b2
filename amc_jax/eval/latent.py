"""Latent-space analysis (paper Sec. "Latent-Space Analysis", Fig. codebook-tsne; SPEC section 5).

Per arm, on labeled evaluation examples (training-batch layout, FK labels):
  single  nearest-code accuracy of d_M (max cosine to the arm's codebook is the labeled atom) and the mean angle to
          the target code;
  dual    top-2 accuracy (the two nearest codes are the two labeled atoms) and the mean angle to the normalized
          weighted Top-2 target normalize(w1 e_k1 + w2 e_k2);
  codebook the mean pairwise angle between the arm's 13 codes, beside the same at initialization and each code's
          cosine to its initial value when the checkpoint records the initial codebook
          (`amc_jax.training.codebook_record`): random rows are ~90 deg apart, so a separation near 90 deg with
          cosines ~1 to init reports the random draw, not a learned codebook;
  t-SNE   of d_M per arm (sklearn), colored by target atom, dual samples two-tone.
Mechanism check: with the observation, the prefix cache, the noisy action and the flow time fixed, the final
action-expert hidden state with z_M is compared with z removed (no cross-attention condition) and with z_M shuffled
across the batch (rolled by one): relative RMS change in %, 100 * rms(h' - h) / rms(h), per domain.

Data (`run_on_dataset`): the held-out split (episodes training never reads), per arm up to 900 single + 900 dual
samples (the paper's sets; seeded, `amc_jax.eval.samples.balanced_selection`), and 32 samples per task domain for
the mechanism check; the table says how many there were.

Outputs: records.jsonl.gz (one record per (sample, arm) direction and per mechanism sample), latent.md and
latent.json rebuilt from the records alone (`summarize`), tsne_right.png, tsne_left.png.

Axis legend: B batch, N samples, Z latent width, M atoms (13), H horizon, D_1 action-expert width, arm axis 2 =
[right, left].
"""

from __future__ import annotations

import json
import os
import weakref
from collections.abc import Iterable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from amc_jax.atoms import ARMS
from amc_jax.atoms import ATOM_NAMES
from amc_jax.conventions import LabelKind
from amc_jax.eval import latent_breakdown as breakdown
from amc_jax.eval import metrics as M
from amc_jax.eval import records as rec_lib
from amc_jax.eval import samples as S
from amc_jax.eval import stats
from amc_jax.eval.budget import describe
from amc_jax.nn.pi05 import Observation

__all__ = ["collect", "direction_records", "hidden_rms_change", "hidden_sq_sums", "latent_report", "plot_tsne",
           "run_latent", "run_on_dataset", "summarize"]  # fmt: skip


def collect(policy, batches: Iterable[dict], max_samples: int | None = None) -> dict[str, np.ndarray]:
    """d_M, z_M and the labels of evaluation batches: d (N, 2, Z), z_M (N, 2, Z), label_kind (N, 2), weights,
    frame_index (N,)."""
    out: dict[str, list] = {"d": [], "z_M": [], "label_kind": [], "label_weights": [], "frame_index": []}
    n = 0
    model = policy.model
    images = policy.cfg.images

    def coords(p, o):
        prefix = model.apply({"params": p}, o, images=images, method="encode")
        return model.apply({"params": p}, prefix, method="coordinates")

    coords_fn = policy.jit(coords)
    for batch in batches:
        coords = coords_fn(policy.params, Observation.from_batch(batch))
        out["d"].append(np.asarray(coords.d))
        out["z_M"].append(np.asarray(coords.z_M))
        out["label_kind"].append(np.asarray(batch["label_kind"]))
        out["label_weights"].append(np.asarray(batch["label_weights"]))
        fi = batch.get("frame_index")
        out["frame_index"].append(np.asarray(fi) if fi is not None else np.full(len(out["d"][-1]), -1))
        n += len(out["d"][-1])
        if max_samples is not None and n >= max_samples:
            break
    if not out["d"]:
        raise ValueError("latent analysis got no batches")
    res = {k: np.concatenate(v)[:max_samples] for k, v in out.items()}
    return res


def codebooks(params) -> np.ndarray:
    """The two arms' codebooks (2, M, Z), rows on the unit sphere (as AMC.codebook normalizes them)."""
    raw = np.asarray(params["amc"]["codebook"], np.float64)
    return raw / np.linalg.norm(raw, axis=-1, keepdims=True)


def latent_report(d: np.ndarray, kind: np.ndarray, weights: np.ndarray, codebook: np.ndarray,
                  init_codebook: np.ndarray | None = None) -> dict:  # fmt: skip
    """The per-arm numbers of the paper's latent analysis (see module docstring); NaN where a subset is empty.
    With `init_codebook` (2, M, Z), also the separation at init and the codes' cosines to their initial values."""
    rows = {}
    for a, arm in enumerate(ARMS):
        cb = codebook[a]
        single = kind[:, a] == LabelKind.SINGLE
        dual = kind[:, a] == LabelKind.DUAL
        r = {"n_single": int(single.sum()), "n_dual": int(dual.sum()),
             "codebook_separation_deg": M.codebook_separation_deg(cb)}  # fmt: skip
        if init_codebook is not None:
            ch = M.codebook_change(init_codebook[a], cb)
            r.update({"codebook_separation_init_deg": ch["separation_init_deg"],
                      "codebook_cos_to_init_max": ch["cos_to_init_max"],
                      "codebook_cos_to_init_mean": ch["cos_to_init_mean"]})  # fmt: skip
        if single.any():
            tgt = np.argmax(weights[single, a], axis=-1)
            r["nearest_code_acc"] = M.nearest_code_accuracy(d[single, a], cb, tgt)
            r["single_angle_deg"] = float(np.mean(M.angles_deg(d[single, a], cb[tgt])))
        if dual.any():
            w = weights[dual, a]
            top = np.argsort(-w, axis=-1, kind="stable")[:, :2]
            wt = np.take_along_axis(w, top, axis=-1)
            wt = wt / wt.sum(-1, keepdims=True)
            target = wt[:, :1] * cb[top[:, 0]] + wt[:, 1:] * cb[top[:, 1]]
            r["top2_acc"] = M.top2_accuracy(d[dual, a], cb, top)
            r["dual_angle_deg"] = float(np.mean(M.angles_deg(d[dual, a], target)))
        rows[arm] = r
    return rows


def plot_tsne(d: np.ndarray, kind: np.ndarray, weights: np.ndarray, out_dir, seed: int = 0) -> list[Path]:
    """One t-SNE PNG per arm of the labeled (single / dual) directions; colors = target atom, dual two-tone."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE

    paths = []
    cmap = plt.get_cmap("tab20")
    for a, arm in enumerate(ARMS):
        keep = np.isin(kind[:, a], (LabelKind.SINGLE, LabelKind.DUAL))
        fig, ax = plt.subplots(figsize=(5, 5))
        if keep.sum() >= 3:
            x = d[keep, a]
            emb = TSNE(n_components=2, perplexity=min(30.0, (len(x) - 1) / 3.0), init="pca",
                       random_state=seed).fit_transform(x)  # fmt: skip
            top = np.argsort(-weights[keep, a], axis=-1, kind="stable")[:, :2]
            is_dual = kind[keep, a] == LabelKind.DUAL
            for k in range(len(ATOM_NAMES)):
                m = (top[:, 0] == k) & ~is_dual
                if m.any():
                    ax.scatter(emb[m, 0], emb[m, 1], s=14, color=cmap(k), label=ATOM_NAMES[k])
            if is_dual.any():
                ax.scatter(emb[is_dual, 0], emb[is_dual, 1], s=22, c=[cmap(k) for k in top[is_dual, 0]],
                           edgecolors=[cmap(k) for k in top[is_dual, 1]], linewidths=1.5)  # fmt: skip
            if (~is_dual).any():
                ax.legend(fontsize=6, ncol=2)
        ax.set_title(f"t-SNE of d_M, {arm} arm (n={int(keep.sum())})")
        p = Path(out_dir) / f"tsne_{arm}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)
    return paths


_HIDDEN_FNS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _hidden_fns(policy):
    """The jitted final hidden state with z and with z removed, pure in (params, prefix, x_t, t[, z]) and compiled
    once per policy (a closure over the batch would recompile per batch and bake the params in as constants)."""
    if policy not in _HIDDEN_FNS:
        model = policy.model

        def hidden(p, prefix, x_t, t, z):
            return model.apply({"params": p}, prefix, x_t, t, z, None, return_hidden=True, method="velocity")[1]

        _HIDDEN_FNS[policy] = (
            policy.jit(hidden),
            policy.jit(lambda p, prefix, x_t, t: hidden(p, prefix, x_t, t, None)),
        )
    return _HIDDEN_FNS[policy]


def hidden_sq_sums(policy, batch: dict, rng, time: float = 0.5) -> dict[str, np.ndarray]:
    """Per sample (B,): sum of squares of the final action-expert hidden state h, of h(z removed) - h and of
    h(z shuffled) - h, and the element count; the relative RMS change of a set is 100 sqrt(sum d^2 / sum h^2)."""
    params = policy.params
    obs = Observation.from_batch(batch)
    prefix, z_m = policy.encode_fn(params, obs)
    b = z_m.shape[0]
    if b < 2:
        raise ValueError("shuffling z_M needs a batch of at least 2")
    noise = jax.random.normal(rng, np.shape(batch["actions"]), jnp.float32)
    t = jnp.full((b,), time, jnp.float32)
    x_t = t[:, None, None] * noise + (1.0 - t[:, None, None]) * jnp.asarray(batch["actions"], jnp.float32)
    with_z, without_z = _hidden_fns(policy)
    h = np.asarray(with_z(params, prefix, x_t, t, z_m), np.float64)
    h_removed = np.asarray(without_z(params, prefix, x_t, t), np.float64)
    h_shuffled = np.asarray(with_z(params, prefix, x_t, t, jnp.roll(z_m, 1, axis=0)), np.float64)
    per = lambda x: np.sum(x.reshape(b, -1) ** 2, axis=1)  # noqa: E731
    return {"sq_h": per(h), "sq_removed": per(h_removed - h), "sq_shuffled": per(h_shuffled - h),
            "count": np.full(b, h[0].size, np.int64)}  # fmt: skip


def _rms_pct(sq: dict) -> dict[str, float]:
    base = float(np.sum(sq["sq_h"]))
    return {"removed_pct": 100.0 * float(np.sqrt(np.sum(sq["sq_removed"]) / base)),
            "shuffled_pct": 100.0 * float(np.sqrt(np.sum(sq["sq_shuffled"]) / base))}  # fmt: skip


def hidden_rms_change(policy, batch: dict, rng, time: float = 0.5) -> dict[str, float]:
    """Relative RMS change (%) of the final action-expert hidden state when z_M is removed or shuffled."""
    return _rms_pct(hidden_sq_sums(policy, batch, rng, time))


# ------------------------------------------------------------------------------------------- records and tables
def direction_records(data: dict, codebook: np.ndarray, selection: dict | None = None,
                      frame_meta: dict | None = None) -> list[dict]:  # fmt: skip
    """One record per labeled (sample, arm): target atoms and weights, the cosines to the arm's 13 codes, hit
    (nearest code = the label for single, two nearest = the two labels for dual) and the angle to the target.

    selection: {(arm index, "single" | "dual"): dataset frames to keep} (None: every single / dual label);
    frame_meta: {dataset frame: {"episode", "family"}} copied into the records."""
    recs = []
    for a, arm in enumerate(ARMS):
        cb = codebook[a]
        for name, code in S.KINDS.items():
            rows = np.flatnonzero(data["label_kind"][:, a] == code)
            if selection is not None:
                keep = set(int(f) for f in selection.get((a, name), ()))
                rows = np.array([i for i in rows if int(data["frame_index"][i]) in keep], np.int64)
            if not len(rows):
                continue
            d, w = data["d"][rows, a], data["label_weights"][rows, a]
            cos = M._cosines(d, cb)
            if name == "single":
                tgt = np.argmax(w, axis=-1)
                hit = np.argmax(cos, axis=1) == tgt
                ang = M.angles_deg(d, cb[tgt])
                atoms, wts = tgt[:, None], np.ones((len(rows), 1))
            else:
                top = np.argsort(-w, axis=-1, kind="stable")[:, :2]
                wts = np.take_along_axis(w, top, axis=-1)
                wts = wts / wts.sum(-1, keepdims=True)
                target = wts[:, :1] * cb[top[:, 0]] + wts[:, 1:] * cb[top[:, 1]]
                near = np.sort(np.argsort(-cos, axis=1, kind="stable")[:, :2], axis=1)
                hit = np.all(near == np.sort(top, axis=1), axis=1)
                ang = M.angles_deg(d, target)
                atoms = top
            for j, i in enumerate(rows):
                f = int(data["frame_index"][i])
                recs.append({"record": "direction", "frame": f, **((frame_meta or {}).get(f, {})), "arm": arm,
                             "kind": name, "atoms": atoms[j].tolist(), "weights": wts[j].tolist(),
                             "hit": bool(hit[j]), "angle_deg": float(ang[j]), "cos": cos[j].tolist()})  # fmt: skip
    return recs


def summarize(header: dict, records: list[dict]) -> dict:
    """The table from the records alone: per arm the single / dual counts (and how many the split held), hit rates
    (%) with 95% Wilson intervals, mean angles, the codebook separation; per domain the z_M removal / shuffle RMS;
    the same accuracies by episode family (intervals in rows and in episodes) and by atom (`latent_breakdown`)."""
    per_arm = {}
    avail = header.get("available") or {}
    for arm in ARMS:
        r = {"codebook_separation_deg": (header.get("codebook_separation_deg") or {}).get(arm)}
        ch = (header.get("codebook_init") or {}).get(arm)
        if ch is not None:
            r.update({"codebook_separation_init_deg": ch["separation_init_deg"],
                      "codebook_cos_to_init_max": ch["cos_to_init_max"],
                      "codebook_cos_to_init_mean": ch["cos_to_init_mean"]})  # fmt: skip
        for name, hit_key, ang_key in (("single", "nearest_code_acc", "single_angle_deg"),
                                       ("dual", "top2_acc", "dual_angle_deg")):  # fmt: skip
            rs = [x for x in records if x.get("record") == "direction" and x["arm"] == arm and x["kind"] == name]
            k = sum(x["hit"] for x in rs)
            r[f"n_{name}"] = len(rs)
            r[f"available_{name}"] = (avail.get(arm) or {}).get(name)
            if rs:
                lo, hi = stats.wilson_interval(k, len(rs))
                r[hit_key], r[f"{hit_key}_ci"] = k / len(rs), [lo, hi]
                r[ang_key] = float(np.mean([x["angle_deg"] for x in rs]))
        per_arm[arm] = r
    mech = [x for x in records if x.get("record") == "mechanism"]
    rms = {}
    doms = list(dict.fromkeys(x["domain"] for x in mech))
    for dom in doms + (["all"] if mech and "all" not in doms else []):
        xs = mech if dom == "all" else [x for x in mech if x["domain"] == dom]
        sq = {k: np.array([x[k] for x in xs], np.float64) for k in ("sq_h", "sq_removed", "sq_shuffled")}
        rms[dom] = {"n": len(xs), **_rms_pct(sq)}
    return {
        "per_arm": per_arm,
        "hidden_rms": rms,
        "by_family": breakdown.by_family(records, "single"),
        "by_family_dual": breakdown.by_family(records, "dual"),
        "per_atom": breakdown.per_atom(records),
    }


def markdown(summary: dict, header: dict | None = None) -> str:
    header = header or {}
    f = lambda v: "-" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.2f}"  # noqa: E731

    def acc(r, key):
        v = r.get(key)
        if v is None:
            return "-"
        lo, hi = r[f"{key}_ci"]
        return f"{100 * v:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"

    def n(r, name):
        a = r.get(f"available_{name}")
        return f"{r[f'n_{name}']}" + (f" of {a}" if a is not None and a != r[f"n_{name}"] else "")

    head = ("| Arm | n single | nearest-code acc (%) | angle to code (deg) | n dual | top-2 acc (%) | "
            "angle to Top-2 target (deg) | codebook separation (deg) | separation at init (deg) | "
            "code cos to init (max / mean) |")  # fmt: skip
    lines = ["### Latent analysis", "", head, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for arm, r in summary["per_arm"].items():
        cos = r.get("codebook_cos_to_init_max")
        cos_txt = "-" if cos is None else f"{cos:.4f} / {r['codebook_cos_to_init_mean']:.4f}"
        lines.append(f"| {arm} | {n(r, 'single')} | {acc(r, 'nearest_code_acc')} | {f(r.get('single_angle_deg'))} | "
                     f"{n(r, 'dual')} | {acc(r, 'top2_acc')} | {f(r.get('dual_angle_deg'))} | "
                     f"{f(r['codebook_separation_deg'])} | {f(r.get('codebook_separation_init_deg'))} | "
                     f"{cos_txt} |")  # fmt: skip
    rms = summary.get("hidden_rms") or {}
    if rms:
        lines += ["", "| z_M check: domain | n | removed: hidden-state RMS change (%) | shuffled (%) |",
                  "|---|---:|---:|---:|"]  # fmt: skip
        lines += [f"| {d} | {r['n']} | {f(r['removed_pct'])} | {f(r['shuffled_pct'])} |" for d, r in rms.items()]
    more = breakdown.breakdown_markdown(summary.get("by_family") or {}, summary.get("per_atom") or {},
                                        summary.get("by_family_dual"))  # fmt: skip
    if more:
        lines += ["", more.rstrip("\n")]
    notes = []
    if header.get("split"):
        notes.append(f"Samples from split `{header['split']}` ({header.get('episodes', '?')} episodes); up to "
                     f"{header.get('per_kind', '?')} single + {header.get('per_kind', '?')} dual per arm (\"n of m\": "
                     f"m in the split), {header.get('per_domain', '?')} per domain for the z_M check.")  # fmt: skip
    notes.append("[95% Wilson interval]; the z_M check pools each domain's squared hidden-state changes.")
    if header.get("policy"):
        notes.append(f"Training budget (updates / samples): {describe(header['policy'].get('budget'))}.")
    return "\n".join(lines) + "\n\n" + " ".join(notes) + "\n"


def run_latent(policy, batches: Iterable[dict], out_dir: str | os.PathLike, *, max_samples: int | None = None,
               rms_batches: Iterable = (), seed: int = 0, selection: dict | None = None,
               frame_meta: dict | None = None, header: dict | None = None,
               init_codebook: np.ndarray | None = None) -> dict:  # fmt: skip
    """The whole analysis; writes records.jsonl.gz, then latent.md / latent.json from the records, and the t-SNEs.

    rms_batches: batches (domain "all") or (domain, batch) pairs for the z_M check; selection / frame_meta: see
    `direction_records`; header: extra records-header fields (policy, split, counts); init_codebook: the
    checkpoint's recorded initial codebook (2, M, Z), whose separation and cosines to the learned codes the header
    records beside the learned separation."""
    if hasattr(policy, "require_amc"):  # baselines have no z_M to analyse
        policy.require_amc("the latent analysis")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = collect(policy, batches, max_samples)
    cb = codebooks(policy.params)
    recs = direction_records(data, cb, selection, frame_meta)
    for i, item in enumerate(rms_batches):
        dom, b = item if isinstance(item, tuple) else ("all", item)
        sq = hidden_sq_sums(policy, b, jax.random.fold_in(jax.random.key(seed), i))
        for j, f in enumerate(np.asarray(b.get("frame_index", np.full(len(sq["sq_h"]), -1)))):
            recs.append({"record": "mechanism", "domain": dom, "frame": int(f), **((frame_meta or {}).get(int(f), {})),
                         **{k: v[j] for k, v in sq.items()}})  # fmt: skip
    head = {**(header or {}), "codebook_separation_deg": {arm: M.codebook_separation_deg(cb[a])
                                                           for a, arm in enumerate(ARMS)}}  # fmt: skip
    if init_codebook is not None:
        head["codebook_init"] = {arm: M.codebook_change(np.asarray(init_codebook)[a], cb[a])
                                 for a, arm in enumerate(ARMS)}  # fmt: skip
    rec_lib.write_records(out, "latent", head, recs)
    head, recs = rec_lib.read_records(out, "latent")
    summary = summarize(head, recs)
    kind = data["label_kind"].copy()
    if selection is not None:  # plot the analysed sets only
        for a in range(2):
            keep = set().union(*(set(int(f) for f in selection.get((a, k), ())) for k in S.KINDS))
            kind[np.array([int(f) not in keep for f in data["frame_index"]], bool), a] = 0
    plot_tsne(data["d"], kind, data["label_weights"], out, seed)
    (out / "latent.md").write_text(markdown(summary, head))
    (out / "latent.json").write_text(json.dumps({**summary, "header": head}, indent=1))
    rms_all = summary["hidden_rms"].get("all")
    return {"per_arm": summary["per_arm"], "hidden_rms": rms_all, "hidden_rms_domains": summary["hidden_rms"],
            "n": int(len(data["d"]))}  # fmt: skip


def run_on_dataset(policy, data_cfg, out_dir, *, split: str = "heldout", per_kind: int = 900, per_domain: int = 32,
                   domains: tuple[str, ...] = ("fruit", "plug", "vase"), batch_size: int = 16, seed: int = 0,
                   meta: dict | None = None, dataset=None,
                   init_codebook: np.ndarray | None = None) -> dict:  # fmt: skip
    """The analysis on a dataset split: balanced per-arm sets and per-domain mechanism samples (module doc)."""
    src = S.open_source(data_cfg, split, dataset=dataset)
    frames, eps, fams = S.frame_info(src)
    chosen, available = S.balanced_selection(S.label_kinds(src), per_kind, seed)
    union = sorted(set().union(*(set(v.tolist()) for v in chosen.values())))
    if not union:
        raise ValueError(f"split {split!r} holds no single or dual FK label: nothing to analyse")
    tfm = S.sample_transform(data_cfg, src, policy.stats, policy.tokenizer, 0)
    mech_sel = S.domain_selection(fams, domains, per_domain, seed)
    mech = [(dom, b) for dom, idx in mech_sel.items() if len(idx) >= 2
            for b in S.sample_batches(src, idx, tfm, batch_size, min_last=2)]  # fmt: skip
    selection = {k: frames[v] for k, v in chosen.items()}
    info = {int(f): {"episode": int(e), "family": str(m)} for f, e, m in zip(frames, eps, fams)}
    header = {"split": split, "episodes": len(src.episodes), "per_kind": per_kind, "per_domain": per_domain,
              "domains": list(domains), "policy": dict(meta or {}),
              "available": {arm: {k: available[(a, k)] for k in S.KINDS} for a, arm in enumerate(ARMS)},
              "mechanism_available": {d: int(np.sum(fams == d)) for d in domains}}  # fmt: skip
    return run_latent(policy, S.sample_batches(src, union, tfm, batch_size), out_dir, rms_batches=mech, seed=seed,
                      selection=selection, frame_meta=info, header=header, init_codebook=init_codebook)  # fmt: skip
