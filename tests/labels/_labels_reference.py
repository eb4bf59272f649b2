"""Float64 numpy/scipy re-implementation of the SPEC section 2 gate, written loop-by-loop with Python branching,
as an independent reference for `amc_jax.labels` (tests only).

`ref_gate` also returns margins: `margin_s`, the smallest distance of a score to the activity threshold or to a
tie that changes the outcome, and `margin_p`, the same for the probabilities (order and gate thresholds), so
random cross-checks can skip cases where float32 rounding may legitimately flip the outcome.
"""

import math

import numpy as np
from scipy.spatial.transform import Rotation

from amc_jax.atoms import HOLD
from amc_jax.atoms import OPPOSITE

NONE, SINGLE, DUAL, DROP, HOLD_KIND = 0, 1, 2, 3, 4


def ref_scores(pos, rot, cfg):
    pos = np.asarray(pos, np.float64)
    rot = np.asarray(rot, np.float64)
    n, L = cfg.n_blocks, cfg.block_len
    dt = L / cfg.fps
    out = np.zeros((n, 12))
    for b in range(n):
        i0, i1 = b * L, (b + 1) * L
        v = (pos[i1] - pos[i0]) / dt / cfg.trans_scale
        w = Rotation.from_matrix(rot[i1] @ rot[i0].T).as_rotvec() / dt / cfg.rot_scale
        comp = list(v) + list(w)
        for c in range(6):
            out[b, 2 * c] = comp[c]
            out[b, 2 * c + 1] = -comp[c]
    return out


def ref_displacement(pos, rot):
    pos = np.asarray(pos, np.float64)
    rot = np.asarray(rot, np.float64)
    return np.concatenate([pos[-1] - pos[0], Rotation.from_matrix(rot[-1] @ rot[0].T).as_rotvec()])


def _desc(values):
    return sorted(range(len(values)), key=lambda k: (-values[k], k))


def ref_gate(scores, cfg):
    scores = np.asarray(scores, np.float64)
    nb = cfg.n_blocks
    ev = np.zeros(13)
    margin_s = math.inf
    tops, actives = [], []
    for b in range(nb):
        s = scores[b]
        o = _desc(s)
        t1, t2 = o[0], o[1]
        # ties only matter where they change something, and only in active blocks: the top atom (opposition check,
        # evidence split) always, the second vs third only while the second still gets non-negligible weight
        active = s[t1] > cfg.active_threshold
        margin_s = min(margin_s, abs(s[t1] - cfg.active_threshold))
        if active and s[t1] != s[t2]:
            margin_s = min(margin_s, s[t1] - s[t2])
        if active and s[t2] != s[o[2]] and s[t1] - s[t2] < 20 * cfg.temperature:
            margin_s = min(margin_s, s[t2] - s[o[2]])
        tops.append(t1)
        actives.append(active)
        if active:
            m = max(s[t1], s[t2])
            e1, e2 = math.exp((s[t1] - m) / cfg.temperature), math.exp((s[t2] - m) / cfg.temperature)
            ev[t1] += e1 / (e1 + e2)
            ev[t2] += e2 / (e1 + e2)
        else:
            ev[HOLD] += 1.0
    p = ev / nb
    order = _desc(p)
    ps = [p[k] for k in order]
    margin = math.inf
    for i in range(cfg.drop_top_k):
        # the leading atom always matters; further down only atoms with non-negligible probability do
        if ps[i] != ps[i + 1] and (i == 0 or ps[i] > 1e-5):
            margin = min(margin, ps[i] - ps[i + 1])
    a1, a2 = order[0], order[1]
    n_active = sum(actives)
    tol = cfg.prob_tol
    single_t, sum_t, p2_t, p3_t = cfg.single_p1 - tol, cfg.dual_sum - tol, cfg.dual_p2 - tol, cfg.dual_p3_max + tol
    margin = min(margin, abs(ps[0] - single_t), abs(ps[0] + ps[1] - sum_t), abs(ps[1] - p2_t), abs(ps[2] - p3_t))

    def opposed(a):
        return a != HOLD and any(act and top == OPPOSITE[a] for act, top in zip(actives, tops))

    enough = n_active >= cfg.min_active_frac * nb
    w = np.zeros(13)
    atoms = [-1, -1]
    if n_active == 0:
        kind = HOLD_KIND
    elif ps[0] >= single_t:
        if opposed(a1) or not enough:
            kind = NONE
        else:
            kind = HOLD_KIND if a1 == HOLD else SINGLE
    elif (
        ps[0] + ps[1] >= sum_t and ps[1] >= p2_t and ps[2] <= p3_t and a1 != HOLD and a2 != HOLD and OPPOSITE[a1] != a2
    ):
        kind = NONE if (opposed(a1) or opposed(a2) or not enough) else DUAL
    else:
        kind = NONE if (cfg.inactive_rejects_drop and not enough) else DROP
    if kind == SINGLE:
        w[a1] = 1.0
        atoms = [a1, -1]
    elif kind == DUAL:
        w[a1], w[a2] = ps[0] / (ps[0] + ps[1]), ps[1] / (ps[0] + ps[1])
        atoms = [a1, a2]
    elif kind == DROP:
        k = cfg.drop_top_k
        for i in range(k):
            w[order[i]] = ps[i]
        w /= sum(ps[:k])
    elif kind == HOLD_KIND:
        w[HOLD] = 1.0
        atoms = [HOLD, -1]
    return dict(kind=kind, atoms=atoms, weights=w, probs=p, n_active=n_active, margin_p=margin, margin_s=margin_s)


def ref_label(pos, rot, cfg):
    out = ref_gate(ref_scores(pos, rot, cfg), cfg)
    out["displacement"] = ref_displacement(pos, rot)
    return out
