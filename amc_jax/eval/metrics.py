"""Pure evaluation metrics (no model): atomic steering, latent geometry, force-ablation RMSE.

Steering (paper Sec. "Atomic Steering", SPEC section 5). A displacement `disp` is the horizon-50 endpoint of one arm
relative to its horizon-start TCP pose, in the robot base frame: [dp (3, metres), rotvec (3, radians)], rotvec =
log(R_H R_0^T) (the spatial rotation log, as the FK labels use). An intervention requests one atom (single) or two
compatible atoms (dual) of one arm; `atoms` is (..., 2) int with -1 padding the second slot of a single.
  absolute      every requested signed component of disp exceeds the threshold (10 mm / 2 deg);
  vs. Empty     the same test on the prompted endpoint relative to the Empty-prompt endpoint;
  pair sep.     the endpoints under a mode and under its exact reversal are ordered correctly (the mode's endpoint
                lies further along each requested signed direction than the reversed one) by more than the
                threshold; neither has to clear the threshold on its own.
Relative endpoints compose exactly: with R_a = exp(r_a) R_0 and R_b = exp(r_b) R_0, the rotation of a relative to b
is log(R_a R_b^T) = log(exp(r_a) exp(r_b)^T), so no start pose is needed.

Latent (paper Sec. "Latent-Space Analysis"): nearest-code / top-2 accuracy, angles to the target direction, mean
pairwise codebook separation, all by cosine similarity in the latent space.

Axis legend: N interventions / samples, M atoms (13), Z latent width, H horizon, J joint dims, arm axis 2 = [right,
left].
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool
from jaxtyping import Float
from jaxtyping import Int
from scipy.spatial.transform import Rotation

from amc_jax.atoms import HOLD
from amc_jax.atoms import NUM_ATOMS
from amc_jax.atoms import OPPOSITE
from amc_jax.atoms import SIGNED_COMPONENTS

__all__ = [
    "TRANS_THRESHOLD_M",
    "ROT_THRESHOLD_RAD",
    "absolute_success",
    "angles_deg",
    "check_atoms",
    "codebook_change",
    "codebook_separation_deg",
    "nearest_code_accuracy",
    "pair_separation",
    "relative_disp",
    "reversed_mode",
    "signed_components",
    "suffix_mse",
    "suffix_weighted_rmse",
    "top2_accuracy",
    "vs_empty_success",
    "weighted_rmse",
]

TRANS_THRESHOLD_M = 0.010
ROT_THRESHOLD_RAD = float(np.deg2rad(2.0))


def check_atoms(atoms: Int[np.ndarray, "... 2"]) -> np.ndarray:
    """Validate an intervention's atoms: slot 0 a signed atom, slot 1 a signed atom or -1, the two compatible."""
    a = np.asarray(atoms)
    if a.ndim < 1 or a.shape[-1] != 2 or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"atoms must be an integer array (..., 2) with -1 padding singles, got {a.dtype} {a.shape}")
    first, second = a[..., 0], a[..., 1]
    if np.any((first < 0) | (first >= HOLD)):
        raise ValueError(f"atoms[..., 0] must be a signed atom in [0, {HOLD}) (hold has no direction), got {a}")
    if np.any((second < -1) | (second >= HOLD)):
        raise ValueError(f"atoms[..., 1] must be -1 (single) or a signed atom in [0, {HOLD}), got {a}")
    dual = second >= 0
    if np.any(dual & ((first == second) | (OPPOSITE[np.clip(first, 0, NUM_ATOMS - 1)] == second))):
        raise ValueError(f"a dual intervention needs two distinct, non-opposite atoms, got {a}")
    return a


def _component_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    idx = np.array([kind * 3 + axis for kind, axis, _ in SIGNED_COMPONENTS])
    sign = np.array([s for _, _, s in SIGNED_COMPONENTS], np.float64)
    thr = np.array([TRANS_THRESHOLD_M if kind == 0 else ROT_THRESHOLD_RAD for kind, _, _ in SIGNED_COMPONENTS])
    return idx, sign, thr


def signed_components(disp: Float[np.ndarray, "... 6"], atoms: Int[np.ndarray, "... 2"]) -> np.ndarray:
    """The signed displacement along each requested atom (..., 2): + means "moved the requested way"; NaN pads."""
    disp = np.asarray(disp, np.float64)
    atoms = check_atoms(atoms)
    if disp.shape[-1] != 6:
        raise ValueError(f"disp must be (..., 6) = [dp, rotvec], got {disp.shape}")
    idx, sign, _ = _component_table()
    k = np.clip(atoms, 0, None)
    val = np.take_along_axis(np.broadcast_to(disp, atoms.shape[:-1] + (6,)), idx[k], axis=-1) * sign[k]
    return np.where(atoms >= 0, val, np.nan)


def _passes(disp, atoms, trans_threshold, rot_threshold) -> np.ndarray:
    atoms = check_atoms(atoms)
    comp = signed_components(disp, atoms)
    is_rot = np.array([kind for kind, _, _ in SIGNED_COMPONENTS])[np.clip(atoms, 0, None)] == 1
    thr = np.where(is_rot, rot_threshold, trans_threshold)
    ok = np.where(atoms >= 0, comp > thr, True)  # the padded slot of a single never fails
    return np.asarray(np.all(ok, axis=-1))  # a 0-d array for one endpoint, not a numpy scalar


def relative_disp(disp_a: Float[np.ndarray, "... 6"], disp_b: Float[np.ndarray, "... 6"]) -> np.ndarray:
    """Endpoint a relative to endpoint b (same start): [dp_a - dp_b, log(exp(r_a) exp(r_b)^T)] (see module doc)."""
    a, b = np.asarray(disp_a, np.float64), np.asarray(disp_b, np.float64)
    if a.shape[-1] != 6 or b.shape[-1] != 6:
        raise ValueError(f"displacements must be (..., 6), got {a.shape} and {b.shape}")
    a, b = np.broadcast_arrays(a, b)
    lead = a.shape[:-1]
    ra = Rotation.from_rotvec(a[..., 3:].reshape(-1, 3))
    rb = Rotation.from_rotvec(b[..., 3:].reshape(-1, 3))
    rot = (ra * rb.inv()).as_rotvec().reshape(lead + (3,))
    return np.concatenate([a[..., :3] - b[..., :3], rot], axis=-1)


def absolute_success(
    disp: Float[np.ndarray, "... 6"],
    atoms: Int[np.ndarray, "... 2"],
    *,
    trans_threshold: float = TRANS_THRESHOLD_M,
    rot_threshold: float = ROT_THRESHOLD_RAD,
) -> Bool[np.ndarray, "..."]:
    """Absolute: the endpoint moves in every requested signed base-frame direction by more than the threshold."""
    return _passes(disp, atoms, trans_threshold, rot_threshold)


def vs_empty_success(
    disp: Float[np.ndarray, "... 6"],
    disp_empty: Float[np.ndarray, "... 6"],
    atoms: Int[np.ndarray, "... 2"],
    *,
    trans_threshold: float = TRANS_THRESHOLD_M,
    rot_threshold: float = ROT_THRESHOLD_RAD,
) -> Bool[np.ndarray, "..."]:
    """Vs. Empty: the signed threshold applied to the prompted endpoint relative to the Empty-prompt endpoint."""
    return _passes(relative_disp(disp, disp_empty), atoms, trans_threshold, rot_threshold)


def reversed_mode(atoms: Int[np.ndarray, "... 2"]) -> np.ndarray:
    """The exact reversal of a mode: every requested atom replaced by its opposite (-1 padding kept)."""
    a = check_atoms(atoms)
    return np.where(a >= 0, OPPOSITE[np.clip(a, 0, None)], -1).astype(a.dtype)


def pair_separation(
    disp_a: Float[np.ndarray, "... 6"],
    disp_b: Float[np.ndarray, "... 6"],
    atoms_a: Int[np.ndarray, "... 2"],
    atoms_b: Int[np.ndarray, "... 2"],
    *,
    trans_threshold: float = TRANS_THRESHOLD_M,
    rot_threshold: float = ROT_THRESHOLD_RAD,
) -> Bool[np.ndarray, "..."]:
    """Pair separation: endpoint a lies beyond endpoint b along every atom of a by more than the threshold.

    atoms_b must be the exact reversal of atoms_a (slot order free); anything else is not a pair and raises.
    """
    a, b = check_atoms(atoms_a), check_atoms(atoms_b)
    a, b = np.broadcast_arrays(a, b)
    rev = reversed_mode(a)
    same = (rev == b) | (rev[..., ::-1] == b)
    if not np.all(np.all(same, axis=-1)):
        bad = np.argwhere(~np.all(same, axis=-1))[0]
        raise ValueError(
            f"pair_separation needs atoms_b = reversal of atoms_a; at {tuple(bad)}: {a[tuple(bad)]} vs {b[tuple(bad)]}"
        )
    return _passes(relative_disp(disp_a, disp_b), a, trans_threshold, rot_threshold)


# ------------------------------------------------------------------------------------------- latent geometry
def _unit(x: np.ndarray, axis: int = -1) -> np.ndarray:
    x = np.asarray(x, np.float64)
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    if np.any(n == 0):
        raise ValueError("cannot take the direction of a zero vector")
    return x / n


def _cosines(d: Float[np.ndarray, "N Z"], codebook: Float[np.ndarray, "M Z"]) -> np.ndarray:
    d, c = np.asarray(d), np.asarray(codebook)
    if d.ndim != 2 or c.ndim != 2 or d.shape[1] != c.shape[1]:
        raise ValueError(f"directions (N, Z) and codebook (M, Z) must share Z, got {d.shape} and {c.shape}")
    return _unit(d) @ _unit(c).T


def nearest_code_accuracy(
    d: Float[np.ndarray, "N Z"], codebook: Float[np.ndarray, "M Z"], target: Int[np.ndarray, " N"]
):
    """Fraction of single-atom samples whose nearest code (max cosine) is the labeled atom."""
    cos = _cosines(d, codebook)
    target = np.asarray(target)
    if target.shape != (cos.shape[0],):
        raise ValueError(f"target must be ({cos.shape[0]},), got {target.shape}")
    return float(np.mean(np.argmax(cos, axis=1) == target)) if len(target) else float("nan")


def top2_accuracy(d: Float[np.ndarray, "N Z"], codebook: Float[np.ndarray, "M Z"], targets: Int[np.ndarray, "N 2"]):
    """Fraction of dual samples whose two nearest codes are exactly the two labeled atoms (any order)."""
    cos = _cosines(d, codebook)
    targets = np.asarray(targets)
    if targets.shape != (cos.shape[0], 2):
        raise ValueError(f"targets must be ({cos.shape[0]}, 2), got {targets.shape}")
    if not len(targets):
        return float("nan")
    top = np.sort(np.argsort(-cos, axis=1, kind="stable")[:, :2], axis=1)
    return float(np.mean(np.all(top == np.sort(targets, axis=1), axis=1)))


def angles_deg(d: Float[np.ndarray, "N Z"], target_dirs: Float[np.ndarray, "N Z"]) -> np.ndarray:
    """Angle in degrees between each direction and its target direction (N,)."""
    cos = np.sum(_unit(d) * _unit(target_dirs), axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def codebook_separation_deg(codebook: Float[np.ndarray, "M Z"]) -> float:
    """Mean angle in degrees over all unordered pairs of distinct codes."""
    c = _unit(codebook)
    m = c.shape[0]
    if m < 2:
        raise ValueError("codebook separation needs at least two codes")
    iu = np.triu_indices(m, 1)
    return float(np.mean(np.degrees(np.arccos(np.clip((c @ c.T)[iu], -1.0, 1.0)))))


def codebook_change(init: Float[np.ndarray, "M Z"], learned: Float[np.ndarray, "M Z"]) -> dict[str, float]:
    """How far training moved one arm's codebook: mean pairwise separation before and after (deg) and each code's
    cosine to its own initial value (max, mean, over the codes). A code at cosine ~1 was not learned."""
    a, b = _unit(init), _unit(learned)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"codebook_change needs two (M, Z) codebooks of one shape, got {a.shape} and {b.shape}")
    cos = np.sum(a * b, axis=-1)
    return {
        "separation_init_deg": codebook_separation_deg(a),
        "separation_deg": codebook_separation_deg(b),
        "cos_to_init_max": float(np.max(cos)),
        "cos_to_init_mean": float(np.mean(cos)),
    }


# ------------------------------------------------------------------------------------------- force ablation
def suffix_mse(errors: Float[np.ndarray, "N ..."], offsets: Int[np.ndarray, " N"], horizon: int = 50) -> np.ndarray:
    """Per example (N,): the mean squared error over its regenerated suffix h >= offsets[n] (dims averaged)."""
    e = np.asarray(errors, np.float64)
    o = np.asarray(offsets)
    if e.ndim < 2 or e.shape[1] != horizon or o.shape != (e.shape[0],):
        raise ValueError(f"errors must be (N, {horizon}, ...) with offsets (N,), got {e.shape} and {o.shape}")
    if np.any((o < 0) | (o >= horizon)):
        raise ValueError(f"offsets must lie in [0, {horizon}), got {o}")
    sq = (e**2).reshape(e.shape[0], horizon, -1).mean(axis=-1)  # (N, H)
    keep = np.arange(horizon)[None] >= o[:, None]
    return np.sum(sq * keep, axis=1) / np.sum(keep, axis=1)


def weighted_rmse(per_example_mse: Float[np.ndarray, " N"], offsets: Int[np.ndarray, " N"], horizon: int = 50) -> float:
    """sqrt of the suffix-length weighted mean (weights H - i) of per-example suffix MSEs."""
    w = (horizon - np.asarray(offsets)).astype(np.float64)
    return float(np.sqrt(np.sum(w * np.asarray(per_example_mse, np.float64)) / np.sum(w)))


def suffix_weighted_rmse(
    errors: Float[np.ndarray, "N ..."], offsets: Int[np.ndarray, " N"], horizon: int = 50
) -> float:
    """RMSE over the regenerated suffixes, each example weighted by its suffix length H - i (paper Table force).

    errors[n] are the per-step errors of example n over its suffix steps h >= offsets[n] (earlier steps ignored),
    shaped (N, H, ...); the weighted mean of the per-example mean squared error is taken, then the square root.
    """
    return weighted_rmse(suffix_mse(errors, offsets, horizon), offsets, horizon)
