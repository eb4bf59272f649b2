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
across the batch (rolled by one): relative RMS change in %, 100 * rms(h' - h) / rms(h).

Outputs: latent.md, latent.json, tsne_right.png, tsne_left.png.

Axis legend: B batch, N samples, Z latent width, M atoms (13), H horizon, D_1 action-expert width, arm axis 2 =
[right, left].
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from amc_jax.atoms import ARMS
from amc_jax.atoms import ATOM_NAMES
from amc_jax.conventions import LabelKind
from amc_jax.eval import metrics as M
from amc_jax.nn.pi05 import Observation

__all__ = ["collect", "hidden_rms_change", "latent_report", "plot_tsne", "run_latent"]


def collect(policy, batches: Iterable[dict], max_samples: int | None = None) -> dict[str, np.ndarray]:
    """d_M, z_M and the labels of evaluation batches: d (N, 2, Z), z_M (N, 2, Z), label_kind (N, 2), weights."""
    out: dict[str, list] = {"d": [], "z_M": [], "label_kind": [], "label_weights": []}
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


def hidden_rms_change(policy, batch: dict, rng, time: float = 0.5) -> dict[str, float]:
    """Relative RMS change (%) of the final action-expert hidden state when z_M is removed or shuffled."""
    model, params = policy.model, policy.params
    obs = Observation.from_batch(batch)
    prefix, z_m = policy.encode_fn(params, obs)
    b = z_m.shape[0]
    if b < 2:
        raise ValueError("shuffling z_M needs a batch of at least 2")
    noise = jax.random.normal(rng, np.shape(batch["actions"]), jnp.float32)
    t = jnp.full((b,), time, jnp.float32)
    x_t = t[:, None, None] * noise + (1.0 - t[:, None, None]) * jnp.asarray(batch["actions"], jnp.float32)

    def hidden(z):
        return model.apply({"params": params}, prefix, x_t, t, z, None, return_hidden=True, method="velocity")[1]

    fn = policy.jit(hidden)
    h = np.asarray(fn(z_m), np.float64)
    h_removed = np.asarray(policy.jit(lambda: hidden(None))(), np.float64)
    h_shuffled = np.asarray(fn(jnp.roll(z_m, 1, axis=0)), np.float64)
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    return {"removed_pct": 100.0 * rms(h_removed - h) / rms(h), "shuffled_pct": 100.0 * rms(h_shuffled - h) / rms(h)}


def markdown(report: dict, rms: dict | None) -> str:
    f = lambda v: "-" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.2f}"  # noqa: E731
    pct = lambda v: None if v is None else 100.0 * v  # noqa: E731
    head = ("| Arm | n single | nearest-code acc (%) | angle to code (deg) | n dual | top-2 acc (%) | "
            "angle to Top-2 target (deg) | codebook separation (deg) | separation at init (deg) | "
            "code cos to init (max / mean) |")  # fmt: skip
    lines = ["### Latent analysis", "", head, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for arm, r in report.items():
        cos = r.get("codebook_cos_to_init_max")
        cos_txt = "-" if cos is None else f"{cos:.4f} / {r['codebook_cos_to_init_mean']:.4f}"
        lines.append(f"| {arm} | {r['n_single']} | {f(pct(r.get('nearest_code_acc')))} | "
                     f"{f(r.get('single_angle_deg'))} | {r['n_dual']} | {f(pct(r.get('top2_acc')))} | "
                     f"{f(r.get('dual_angle_deg'))} | "
                     f"{f(r['codebook_separation_deg'])} | {f(r.get('codebook_separation_init_deg'))} | "
                     f"{cos_txt} |")  # fmt: skip
    if rms:
        lines += ["", "| z_M | hidden-state RMS change (%) |", "|---|---:|",
                  f"| removed | {f(rms['removed_pct'])} |", f"| shuffled | {f(rms['shuffled_pct'])} |"]  # fmt: skip
    return "\n".join(lines) + "\n"


def run_latent(policy, batches: Iterable[dict], out_dir: str | os.PathLike, *, max_samples: int | None = None,
               rms_batches: Iterable[dict] = (), seed: int = 0,
               init_codebook: np.ndarray | None = None) -> dict:  # fmt: skip
    """The whole analysis; writes latent.md, latent.json and the t-SNE PNGs into out_dir. `init_codebook`: the
    checkpoint's recorded initial codebook (2, M, Z), reported beside the learned one."""
    if hasattr(policy, "require_amc"):  # baselines have no z_M to analyse
        policy.require_amc("the latent analysis")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = collect(policy, batches, max_samples)
    cb = codebooks(policy.params)
    report = latent_report(data["d"], data["label_kind"], data["label_weights"], cb, init_codebook)
    rms_list = [hidden_rms_change(policy, b, jax.random.fold_in(jax.random.key(seed), i))
                for i, b in enumerate(rms_batches)]  # fmt: skip
    rms = {k: float(np.mean([r[k] for r in rms_list])) for k in ("removed_pct", "shuffled_pct")} if rms_list else None
    plot_tsne(data["d"], data["label_kind"], data["label_weights"], out, seed)
    (out / "latent.md").write_text(markdown(report, rms))
    (out / "latent.json").write_text(json.dumps({"per_arm": report, "hidden_rms": rms}, indent=1))
    return {"per_arm": report, "hidden_rms": rms, "n": int(len(data["d"]))}
