"""Each stage objective against a float64 numpy computation by hand on tiny inputs.

A probe policy returns parameter arrays directly (d, r, v, codebook, force predictions) and records the flow inputs
it is given, so the expected loss can be recomputed independently: the noise is recovered from the recorded x_t.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax.ops.losses import cf_hinge
from amc_jax.ops.losses import two_way_loss
from amc_jax.ops.losses import weighted_cosine_loss
from amc_jax.ops.sphere import safe_normalize
from amc_jax.ops.sphere import spherical_update
from amc_jax.training import losses

B, H, A, Z, M = 4, 6, 32, 5, 13
RIGHT, LEFT = slice(8, 15), slice(0, 7)


def np_normalize(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def np_two_way(d, e, pos, tau):
    s = np_normalize(d) @ np_normalize(e).T / tau
    lse_p = np.log(np.sum(np.exp(-s[pos])))
    lse_n = np.log(np.sum(np.exp(s[~pos])))
    return np.log1p(np.exp(lse_p + lse_n))


def np_weighted_cos(d, e, w):
    u = np_normalize(np.sum(w[:, None] * np_normalize(e), 0))
    return 1.0 - np_normalize(d) @ u


def np_spherical_update(b, r, tmax):
    b = np_normalize(b)
    rp = r - np.sum(r * b, -1, keepdims=True) * b
    n = np.linalg.norm(rp, axis=-1, keepdims=True)
    th = tmax * np.tanh(n / tmax)
    return np_normalize(np.cos(th) * b + np.sin(th) * rp / n)


def np_angle(a, b):
    c = np.clip(np.sum(np_normalize(a) * np_normalize(b), -1), -1, 1)
    return np.arccos(c)


FREE, CAP = math.radians(20), math.radians(45)


def np_hinge(z, d, free=FREE, cap=CAP):
    return (np.maximum(np_angle(z, d) - free, 0) / cap) ** 2


class Probe:
    """Policy whose outputs are parameters: prefix is the vision flag; z enters v linearly via params['w']."""

    theta_max = math.pi / 4  # the bounds of its updates (the hinges' caps)
    force_theta_max = math.pi / 4

    def __init__(self):
        self.calls = []

    def encode(self, params, batch, *, vision):
        return "full" if vision else "drop"

    def codebook(self, params):
        return params["cb"]

    def coordinates(self, params, prefix, d_override=None):
        d = safe_normalize(params["d_full"] if prefix == "full" else params["d_free"])
        base = d if d_override is None else d_override
        return SimpleNamespace(d=d, z_M=spherical_update(base, params["r"], self.theta_max))

    def velocity(self, params, prefix, x_t, time, z, update_mask=None):
        self.calls.append({"x_t": np.asarray(x_t, np.float64), "time": np.asarray(time, np.float64), "z": z})
        return params["v"] + jnp.einsum("brz,rzhc->bhc", z, params["w"])

    def force_correct(self, params, z_m, ws, wf, fv, off):
        return params["zf"], spherical_update(z_m, params["zf"], self.force_theta_max)

    def force_predict(self, params, wrench_slow):
        return params["pred"]


def make_case(seed=0):
    rs = np.random.default_rng(seed)
    params = {
        "cb": rs.standard_normal((2, M, Z)),
        "d_full": rs.standard_normal((B, 2, Z)),
        "d_free": rs.standard_normal((B, 2, Z)),
        "r": 0.6 * rs.standard_normal((B, 2, Z)),
        "v": rs.standard_normal((B, H, A)),
        "w": 0.5 * rs.standard_normal((2, Z, H, A)),
        "zf": 0.3 * rs.standard_normal((B, 2, Z)),
        "pred": rs.standard_normal((B, 2, 24, 6)),
    }
    kind = np.array([[1, 0], [2, 3], [0, 4], [3, 1]], np.int32)
    w = np.zeros((B, 2, M))
    w[0, 0, 2] = 1
    w[1, 0, [0, 4]] = [0.6, 0.4]
    w[1, 1, [1, 3, 5, 7, 9]] = [0.4, 0.2, 0.2, 0.1, 0.1]
    w[2, 1, 12] = 1
    w[3, 0, [2, 6, 8, 10, 11]] = [0.3, 0.3, 0.2, 0.1, 0.1]
    w[3, 1, 5] = 1
    fmask = np.zeros((B, H, A))
    fmask[0, :, RIGHT] = 1
    fmask[1, :, :16] = 1
    fmask[2, :, LEFT] = 1
    fmask[3, :, :16] = 1
    fmask[3, :2] = 0
    batch = {
        "actions": rs.standard_normal((B, H, A)),
        "dct_target": rs.standard_normal((B, H, A)) * fmask,
        "flow_mask": fmask,
        "label_kind": kind,
        "label_weights": w,
        "wrench_slow": rs.standard_normal((B, 2, 8, 10)),
        "wrench_fast": rs.standard_normal((B, 2, 8, 10)),
        "fast_valid": rs.random((B, 2, 8)) > 0.3,
        "rtc_offset": np.array([0, 2, 4, 5], np.int32),
    }
    return params, batch


def to_jax(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) if x.dtype == np.float64 else jnp.asarray(x), tree)


def recorded_noise(call, clean):
    t = call["time"][..., None]
    return (call["x_t"] - (1 - t) * clean) / np.maximum(t, 1e-12)


def np_v(params, z):
    return params["v"] + np.einsum("brz,rzhc->bhc", z, params["w"])


def test_two_way_and_weighted_cosine_terms():
    rs = np.random.default_rng(3)
    for npos in (1, 2, 5):
        d = rs.standard_normal(Z)
        e = rs.standard_normal((M, Z))
        pos = np.zeros(M, bool)
        pos[rs.choice(M, npos, replace=False)] = True
        w = np.where(pos, rs.random(M), 0.0)
        w /= w.sum()
        got = two_way_loss(jnp.asarray(d), jnp.asarray(e), jnp.asarray(pos), 0.1)
        np.testing.assert_allclose(float(got), np_two_way(d, e, pos, 0.1), rtol=1e-5)
        got = weighted_cosine_loss(jnp.asarray(d), jnp.asarray(e), jnp.asarray(w))
        np.testing.assert_allclose(float(got), np_weighted_cos(d, e, w), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(cf_hinge(jnp.array([0.1, 0.2]), jnp.array([0.3, 0.1]), 2e-3), [0.0, 0.102])
    x = np.array([-3.0, -0.5, 0.0, 0.2, 2.0])
    np.testing.assert_allclose(losses.smooth_l1(jnp.asarray(x), 1.0), [2.5, 0.125, 0.0, 0.02, 1.5], rtol=1e-6)


def test_masked_mean_empty_is_zero_with_finite_grad():
    g = jax.grad(lambda x: losses.masked_mean(x**2, jnp.zeros(3)))(jnp.ones(3))
    assert float(losses.masked_mean(jnp.ones(3), jnp.zeros(3))) == 0.0
    assert np.all(np.isfinite(g)) and np.all(g == 0)


def test_zt_loss_by_hand():
    params, batch = make_case(0)
    probe = Probe()
    cfg = losses.LossConfig(stage="zt")
    loss, m = losses.zt_loss(probe, to_jax(params), to_jax(batch), jax.random.key(1), cfg)
    (call,) = probe.calls
    fmask = batch["flow_mask"]
    clean = np.where(fmask > 0, batch["dct_target"], batch["actions"])
    noise = recorded_noise(call, clean)
    assert np.all(call["time"] == call["time"][:, :1]) and np.all((call["time"] > 0) & (call["time"] <= 1))
    d = np_normalize(params["d_free"])  # vision withheld: the drop-images direction conditions the expert
    np.testing.assert_allclose(np.asarray(call["z"]), d, atol=1e-6)
    v = np_v(params, d)
    l_fm = np.sum(fmask * (v - (noise - clean)) ** 2) / np.sum(fmask)
    tw, t2 = 0.0, 0.0
    for a in range(2):
        rows = [i for i in range(B) if batch["label_kind"][i, a] in (1, 2, 4)]
        w = batch["label_weights"]
        tw += np.mean([np_two_way(d[i, a], params["cb"][a], w[i, a] > 0, 0.1) for i in rows])
        t2 += np.mean([np_weighted_cos(d[i, a], params["cb"][a], w[i, a]) for i in rows])
    np.testing.assert_allclose(float(m["flow_dct"]), l_fm, rtol=2e-4)
    np.testing.assert_allclose(float(m["two_way"]), tw, rtol=1e-4)
    np.testing.assert_allclose(float(m["top2"]), t2, rtol=1e-4)
    np.testing.assert_allclose(float(loss), l_fm + 0.1 * tw + 0.1 * t2, rtol=2e-4)


@pytest.mark.parametrize("hold_w", [0.0, 0.3])
def test_hold_row_weight_reweights_the_direction_terms(hold_w):
    """loss.hold_row_weight (issue 27, lead 2): a weighted per-arm mean of z_T's Two-Way / Top-2 and z_M's teacher
    term, hold rows at `hold_w`, against float64 numpy; the flow terms do not change."""
    params, batch = make_case(0)
    batch["label_kind"] = np.array([[1, 4], [4, 3], [0, 4], [4, 1]], np.int32)  # hold rows on both arms
    batch["label_weights"][1, 0] = 0
    batch["label_weights"][1, 0, 12] = batch["label_weights"][0, 1, 12] = batch["label_weights"][2, 1, 12] = 1
    batch["label_weights"][3, 0] = 0
    batch["label_weights"][3, 0, 12] = 1
    kind, w = batch["label_kind"], batch["label_weights"]

    def arm_mean(per, valid):
        out = 0.0
        for a in range(2):
            rw = np.where(kind[:, a] == 4, hold_w, 1.0) * valid[:, a]
            out += np.sum(np.where(rw > 0, per[:, a], 0.0) * rw) / np.sum(rw) if np.sum(rw) > 0 else 0.0
        return out

    base, weighted = losses.LossConfig(stage="zt"), losses.LossConfig(stage="zt", hold_row_weight=hold_w)
    _, m0 = losses.zt_loss(Probe(), to_jax(params), to_jax(batch), jax.random.key(1), base)
    _, m = losses.zt_loss(Probe(), to_jax(params), to_jax(batch), jax.random.key(1), weighted)
    d = np_normalize(params["d_free"])
    atomic = np.isin(kind, (1, 2, 4))
    tw = np.array([[np_two_way(d[i, a], params["cb"][a], w[i, a] > 0, 0.1) for a in range(2)] for i in range(B)])
    t2 = np.array([[np_weighted_cos(d[i, a], params["cb"][a], w[i, a]) for a in range(2)] for i in range(B)])
    np.testing.assert_allclose(float(m["two_way"]), arm_mean(tw, atomic), rtol=1e-4)
    np.testing.assert_allclose(float(m["top2"]), arm_mean(t2, atomic), rtol=1e-4)
    np.testing.assert_allclose(float(m["flow_dct"]), float(m0["flow_dct"]), rtol=1e-6)
    if hold_w != 1.0:
        assert abs(float(m["top2"]) - float(m0["top2"])) > 1e-4  # the weight is used

    _, mz = losses.zm_loss(Probe(), to_jax(params), to_jax(batch), jax.random.key(2),
                           losses.LossConfig(stage="zm", hold_row_weight=hold_w))  # fmt: skip
    d_m, d_t = np_normalize(params["d_full"]), np_normalize(params["d_free"])
    np.testing.assert_allclose(float(mz["teacher_cos"]), arm_mean(1 - np.sum(d_m * d_t, -1), atomic), rtol=2e-4)
    if hold_w == 0.0:  # an arm whose valid rows all weigh 0 must give 0, not NaN, and a finite gradient
        only_hold = {**batch, "label_kind": np.where(np.arange(2)[None, :] == 1, np.where(kind == 1, 4, kind), kind)}
        cfg0 = losses.LossConfig(stage="zm", hold_row_weight=0.0)
        grad = jax.grad(lambda p: losses.zm_loss(Probe(), p, to_jax(only_hold), jax.random.key(2), cfg0)[0])
        assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grad(to_jax(params))))


@pytest.mark.parametrize("teacher", ["online", "table"])
@pytest.mark.parametrize("stabilize", [False, True])
def test_zm_loss_by_hand(stabilize, teacher):
    params, batch = make_case(1)
    if teacher == "table":  # the frozen z_T table's rows (training.teacher): they replace the vision-free pass
        rs = np.random.default_rng(7)
        batch["teacher_d"] = np_normalize(rs.standard_normal(params["d_free"].shape)).astype(np.float32)
        batch["teacher_valid"] = rs.random(batch["label_kind"].shape) < 0.7
    probe = Probe()
    cfg = losses.LossConfig(stage="zm")
    phase = losses.Phase(counterfactual=True, stabilize=stabilize)
    loss, m = losses.zm_loss(probe, to_jax(params), to_jax(batch), jax.random.key(2), cfg, phase)
    call, call_cf = probe.calls
    fmask, acts, w, kind = batch["flow_mask"], batch["actions"], batch["label_weights"], batch["label_kind"]
    noise = recorded_noise(call, acts)
    np.testing.assert_allclose(call_cf["x_t"], call["x_t"])  # same noise and time in the counterfactual pass
    d_m, d_t = np_normalize(params["d_full"]), np_normalize(params["d_free"])
    atomic, drop = np.isin(kind, (1, 2, 4)), kind == 3
    taught = atomic  # rows whose teacher aligns d_M (and replaces it at stabilization)
    if teacher == "table":
        d_t, taught = batch["teacher_d"], atomic & batch["teacher_valid"]
    e = np_normalize(params["cb"])
    mix = np.einsum("bam,amz->baz", w, e)
    u_p = mix / np.maximum(np.linalg.norm(mix, axis=-1, keepdims=True), 1e-300)
    base = d_m
    if stabilize:
        base = np.where(taught[..., None], d_t, np.where(drop[..., None], u_p, d_m))
    z = np_spherical_update(base, params["r"], math.pi / 4)
    z_pred = np_spherical_update(d_m, params["r"], math.pi / 4)
    np.testing.assert_allclose(np.asarray(call["z"]), z, atol=1e-5)
    err = (np_v(params, z) - (noise - acts)) ** 2
    l_flow = np.sum(fmask * err) / np.sum(fmask)

    def arm_mean(per, valid):
        return sum(per[valid[:, a], a].mean() if valid[:, a].any() else 0.0 for a in range(2))

    l_teacher = arm_mean(1 - np.sum(d_m * d_t, -1), taught)
    top5 = np.array([[np_weighted_cos(d_m[i, a], params["cb"][a], w[i, a]) for a in range(2)] for i in range(B)])
    l_top5 = arm_mean(top5, drop)
    l_cone = arm_mean(np_hinge(z_pred, d_m), np.ones_like(atomic))
    # Every row with an atomic arm has exactly one, so the counterfactual arm is determined.
    l_cf = []
    z_cf = z.copy()
    for i in range(B):
        arms = np.flatnonzero(atomic[i])
        if len(arms) == 0:
            continue
        a = int(arms[0])
        sims = np.where(w[i, a] > 0, -np.inf, e[a] @ base[i, a])
        bd = base[i].copy()
        bd[a] = e[a, int(np.argmax(sims))]
        z_cf[i] = np_spherical_update(bd, params["r"][i], math.pi / 4)
    err_cf = (np_v(params, z_cf) - (noise - acts)) ** 2
    for i in range(B):
        arms = np.flatnonzero(atomic[i])
        if len(arms) == 0:
            continue
        ch = RIGHT if arms[0] == 0 else LEFT
        lc = np.sum((fmask * err)[i, :, ch]) / np.sum(fmask[i, :, ch])
        lw = np.sum((fmask * err_cf)[i, :, ch]) / np.sum(fmask[i, :, ch])
        l_cf.append(max(2e-3 + lc - lw, 0.0))
    l_cf = np.mean(l_cf)
    np.testing.assert_allclose(np.asarray(call_cf["z"]), z_cf, atol=1e-5)
    for key, want in [("flow", l_flow), ("teacher_cos", l_teacher), ("top5", l_top5), ("cone", l_cone), ("cf", l_cf)]:
        np.testing.assert_allclose(float(m[key]), want, rtol=2e-4, atol=1e-6, err_msg=key)
    want = l_flow + 0.05 * l_teacher + 0.015 * l_top5 + 0.005 * l_cone + 0.1 * l_cf
    np.testing.assert_allclose(float(loss), want, rtol=2e-4)


def test_zm_teacher_is_stop_gradient():
    params, batch = make_case(2)
    cfg = losses.LossConfig(stage="zm", w_teacher=1.0)
    g = jax.grad(lambda p: losses.zm_loss(Probe(), p, to_jax(batch), jax.random.key(0), cfg)[0])(to_jax(params))
    assert float(jnp.abs(g["d_free"]).max()) == 0.0  # the vision-free teacher gets no gradient
    assert float(jnp.abs(g["cb"]).max()) == 0.0  # codebooks receive no z_M gradient
    assert float(jnp.abs(g["d_full"]).max()) > 0.0


def test_b1_loss_by_hand():
    params, batch = make_case(3)
    cfg = losses.LossConfig(stage="b1")
    loss, _ = losses.b1_loss(Probe(), to_jax(params), to_jax(batch), jax.random.key(0), cfg)
    # Fast sample j at offset o is future step 4 o - 8 + j + 1 (newest 8 samples up to frame anchor + o).
    terms = []
    for i in range(B):
        for a in range(2):
            for j in range(8):
                k = 4 * batch["rtc_offset"][i] - 8 + j
                if k < 0 or not batch["fast_valid"][i, a, j]:
                    continue
                x = params["pred"][i, a, k] - (batch["wrench_fast"][i, a, j, :6] - batch["wrench_slow"][i, a, -1, :6])
                terms.extend(np.where(np.abs(x) < 1, 0.5 * x**2, np.abs(x) - 0.5))
    assert len(terms) > 0
    np.testing.assert_allclose(float(loss), np.mean(terms), rtol=1e-5)
    # A dedicated future window is compared step by step.
    batch["wrench_future"] = rs_future = np.random.default_rng(0).standard_normal((B, 2, 30, 10))
    batch["future_valid"] = np.ones((B, 2, 30), bool)
    loss, _ = losses.b1_loss(Probe(), to_jax(params), to_jax(batch), jax.random.key(0), cfg)
    x = params["pred"] - (rs_future[:, :, :24, :6] - batch["wrench_slow"][:, :, -1:, :6])
    np.testing.assert_allclose(float(loss), np.where(np.abs(x) < 1, 0.5 * x**2, np.abs(x) - 0.5).mean(), rtol=1e-5)
    params["pred"] = params["pred"][..., :5]
    with pytest.raises(ValueError, match="force_predict returned"):
        losses.b1_loss(Probe(), to_jax(params), to_jax(batch), jax.random.key(0), cfg)


def test_b2_loss_by_hand():
    params, batch = make_case(4)
    probe = Probe()
    cfg = losses.LossConfig(stage="b2")
    loss, m = losses.b2_loss(probe, to_jax(params), to_jax(batch), jax.random.key(5), cfg)
    (call,) = probe.calls
    acts, fmask, off = batch["actions"], batch["flow_mask"], batch["rtc_offset"]
    suffix = np.arange(H)[None] >= off[:, None]
    assert np.all(call["time"][~suffix] == 0.0)  # executed prefix: flow time 0 ...
    np.testing.assert_allclose(call["x_t"][~suffix], acts[~suffix], atol=1e-6)  # ... and clean actions
    assert np.all(call["time"][suffix] > 0)
    noise = np.where(suffix[..., None], recorded_noise(call, acts), 0.0)
    z_m = np_spherical_update(np_normalize(params["d_full"]), params["r"], math.pi / 4)
    z_exec = np_spherical_update(z_m, params["zf"], math.pi / 4)
    np.testing.assert_allclose(np.asarray(call["z"]), z_exec, atol=1e-5)
    lm = fmask * suffix[..., None]
    l_flow = np.sum(lm * (np_v(params, z_exec) - (noise - acts)) ** 2) / np.sum(lm)
    l_cone = np_hinge(z_exec, z_m).mean(0).sum()
    np.testing.assert_allclose(float(m["flow_suffix"]), l_flow, rtol=2e-4)
    np.testing.assert_allclose(float(loss), l_flow + 0.005 * l_cone, rtol=2e-4)


def test_hinge_caps_are_the_policys_bounds():
    """The z_M and B2 hinges are capped at the policy's own theta_max / force_theta_max (no separate loss knob)."""

    class Bounded(Probe):
        theta_max = math.radians(30)
        force_theta_max = math.radians(25)

    params, batch = make_case(5)
    _, m = losses.zm_loss(Bounded(), to_jax(params), to_jax(batch), jax.random.key(0), losses.LossConfig(stage="zm"))
    d_m = np_normalize(params["d_full"])
    z_m = np_spherical_update(d_m, params["r"], math.radians(30))
    want = np_hinge(z_m, d_m, cap=math.radians(30)).mean(0).sum()
    assert want > 0 and not np.isclose(want, np_hinge(z_m, d_m).mean(0).sum())  # the cap matters
    np.testing.assert_allclose(float(m["cone"]), want, rtol=2e-4)
    _, m = losses.b2_loss(Bounded(), to_jax(params), to_jax(batch), jax.random.key(0), losses.LossConfig(stage="b2"))
    z_exec = np_spherical_update(z_m, params["zf"], math.radians(25))
    np.testing.assert_allclose(float(m["force_cone"]), np_hinge(z_exec, z_m, cap=math.radians(25)).mean(0).sum(),
                               rtol=2e-4, atol=1e-8)  # fmt: skip


def test_missing_batch_field_is_named():
    params, batch = make_case(0)
    del batch["dct_target"]
    with pytest.raises(KeyError, match="dct_target"):
        losses.zt_loss(Probe(), to_jax(params), to_jax(batch), jax.random.key(0), losses.LossConfig(stage="zt"))
    with pytest.raises(ValueError, match="unknown stage"):
        losses.LossConfig(stage="zq")


@pytest.mark.parametrize("stage", ["zm", "b2"])
def test_padded_steps_keep_their_flow_loss(stage):
    """The loss trusts the pipeline's flow_mask: steps padded past the episode end are trained (issue 16)."""
    params, batch = make_case(3)
    batch["flow_mask"] = np.ones((B, H, A))
    cfg = losses.LossConfig(stage=stage)
    fn = losses.zm_loss if stage == "zm" else losses.b2_loss
    plain = float(fn(Probe(), to_jax(params), to_jax(batch), jax.random.key(4), cfg)[0])
    padded = dict(batch, action_is_pad=np.arange(H)[None].repeat(B, 0) >= H - 2)
    probe = Probe()
    loss = float(fn(probe, to_jax(params), to_jax(padded), jax.random.key(4), cfg)[0])
    assert loss == plain
    # the full-mask flow term is the plain mean over every step and channel (zm: no latent term moves it)
    if stage == "zm":
        clean = batch["actions"]
        noise = recorded_noise(probe.calls[0], clean)
        v = np.asarray(params["v"]) + np.einsum("brz,rzhc->bhc", np.asarray(probe.calls[0]["z"]), params["w"])
        m = fn(Probe(), to_jax(params), to_jax(padded), jax.random.key(4), cfg)[1]
        np.testing.assert_allclose(float(m["flow"]), np.mean((v - (noise - clean)) ** 2), rtol=2e-4)


def test_single_arm_robot_masks_the_absent_arm():
    """A one-arm robot (8-D state, the arm in the right slot): the left arm's rows are out of every term and its
    z_M is not bounded by the cone hinge; L_cf's arm channels are the spec's columns."""
    params, batch = make_case(4)
    batch["label_kind"][:, 1] = 0  # the labels CLI never labels an absent arm
    batch["label_weights"][:, 1] = 0.0
    cfg = losses.LossConfig(stage="zm", state_dim=8, arm_joints=(tuple(range(7)), ()))
    assert cfg.arms_present == (True, False)
    mask = np.asarray(losses._arm_channel_mask(cfg, A))
    assert mask[0].tolist() == [1.0] * 7 + [0.0] * (A - 7) and not mask[1].any()
    _, m = losses.zm_loss(Probe(), to_jax(params), to_jax(batch), jax.random.key(0), cfg)
    d_m = np_normalize(params["d_full"])
    z_pred = np_spherical_update(d_m, params["r"], math.pi / 4)
    np.testing.assert_allclose(float(m["cone"]), np_hinge(z_pred, d_m)[:, 0].mean(), rtol=2e-4, atol=1e-7)
    two = losses.LossConfig(stage="zm")  # both arms present: the left arm's hinge counts too
    _, m2 = losses.zm_loss(Probe(), to_jax(params), to_jax(batch), jax.random.key(0), two)
    np.testing.assert_allclose(float(m2["cone"]), np_hinge(z_pred, d_m).mean(0).sum(), rtol=2e-4, atol=1e-7)
    with pytest.raises(ValueError, match="outside"):
        losses.LossConfig(stage="zm", state_dim=8, arm_joints=(tuple(range(9)), ()))
