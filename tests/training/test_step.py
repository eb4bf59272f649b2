"""The train step: masked optimizer state, frozen leaves bit-identical, sharded == single device, losses fall."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from amc_jax.paths import flatten
from amc_jax.training import losses
from amc_jax.training import optim
from amc_jax.training import sharding as shd
from amc_jax.training import stages
from amc_jax.training.state import init_train_state
from amc_jax.training.step import StageStep
from amc_jax.training.step import jit_train_step

from . import helpers as h

FAST = {"xla_backend_optimization_level": 0}  # compile fast on CPU


def setup_stage(stage, mesh, lr=1e-3, steps=100, ema=None, min_bytes=shd.MIN_FSDP_BYTES, phase=None):
    params0 = h.init_params(jax.random.key(0))
    mask = h.stage_mask(params0, stage)
    sched = optim.make_schedule(optim.ScheduleConfig(lr, lr / 10, 10, steps))
    tx = optim.make_optimizer(sched, mask)
    state, sharding = init_train_state(
        h.init_params, tx, jax.random.key(0), mesh, ema_decay=ema, min_fsdp_bytes=min_bytes, compiler_options=FAST
    )
    cfg = StageStep(losses.LossConfig(stage=stage), mask, sched, phase or losses.Phase())
    step = jit_train_step(h.make_policy(), cfg, mesh, sharding, compiler_options=FAST)
    return state, step, mask


@pytest.fixture(scope="module")
def params0():
    return h.init_params(jax.random.key(0))


@pytest.mark.parametrize("stage", ["zt", "zm", "b1", "b2"])
def test_optimizer_state_only_for_trainable(stage, params0):
    mask = h.stage_mask(params0, stage)
    opt_state = optim.make_optimizer(1e-3, mask).init(params0)
    flat_mask = flatten(mask)
    n_train = sum(flat_mask.values())
    assert 0 < n_train < len(flat_mask)
    # multi_transform keeps one adamw state over the trainable labels: mu / nu exist exactly for trainable leaves.
    inner = opt_state.inner_states[optim.TRAINABLE].inner_state
    adam = [s for s in jax.tree.leaves(inner, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))]
    adam = next(s for s in adam if isinstance(s, optax.ScaleByAdamState))
    mu = flatten(jax.tree.map(lambda x: x, adam.mu, is_leaf=lambda x: isinstance(x, optax.MaskedNode)))
    real = {k for k, v in mu.items() if not isinstance(v, optax.MaskedNode)}
    assert real == {k for k, m in flat_mask.items() if m}
    assert jax.tree.leaves(opt_state.inner_states[optim.FROZEN]) == []
    n_param_sized = optim.count_state_leaves(opt_state)
    assert n_param_sized == 2 * n_train  # mu and nu, nothing for frozen leaves


def test_frozen_leaves_bit_identical_and_trainable_move():
    mesh = shd.make_mesh(1, devices=jax.devices()[:1])
    state, step, mask = setup_stage("zm", mesh, lr=1e-2)
    before = jax.tree.map(np.asarray, state.params)
    with jax.set_mesh(mesh):
        for i in range(3):
            batch = shd.shard_batch(h.make_batch(i), mesh)
            state, metrics = step(state, batch, jax.random.key(7))
    after = jax.tree.map(np.asarray, state.params)
    assert after["amc_codebook"].tobytes() == before["amc_codebook"].tobytes()  # frozen after z_T
    flat_b, flat_a, flat_m = flatten(before), flatten(after), flatten(mask)
    for k, m in flat_m.items():
        if m:
            assert not np.array_equal(flat_a[k], flat_b[k]), k
        else:
            assert flat_a[k].tobytes() == flat_b[k].tobytes(), k
    for key in ("loss", "flow", "teacher_cos", "top5", "cone", "grad_norm", "param_norm", "update_norm", "lr"):
        assert np.isfinite(float(metrics[key])), key
    assert int(state.step) == 3


def test_weight_decay_and_clip_do_not_touch_frozen_leaves():
    params = {"a": jnp.ones(3), "b": jnp.ones(3)}
    tx = optim.make_optimizer(0.1, {"a": True, "b": False}, optim.OptimConfig(weight_decay=0.5))
    st = tx.init(params)
    upd, _ = tx.update({"a": jnp.ones(3), "b": 100 * jnp.ones(3)}, st, params)
    assert np.all(np.asarray(upd["b"]) == 0.0)
    assert np.all(np.asarray(upd["a"]) < 0.0)
    with pytest.raises(ValueError, match="selects no parameter"):
        optim.make_optimizer(0.1, {"a": False})


def test_schedule_matches_paper_shape():
    st = stages.STAGES["b1"]
    cfg = optim.ScheduleConfig(st.lr_peak, st.lr_min, st.warmup_steps, st.steps)
    lr = optim.make_schedule(cfg)
    assert float(lr(cfg.warmup_steps)) == pytest.approx(1e-4)
    assert float(lr(cfg.decay_steps)) == pytest.approx(1e-5)
    assert float(lr(0)) == pytest.approx(1e-4 / 301, rel=1e-4)
    mid = (cfg.warmup_steps + cfg.decay_steps) / 2
    assert float(lr(mid)) == pytest.approx(1e-5 + 0.5 * (1e-4 - 1e-5), rel=1e-4)  # cosine half-way
    with pytest.raises(ValueError):
        optim.ScheduleConfig(1e-4, 1e-5, 500, 400)


def test_fsdp_rule():
    mesh = shd.make_mesh(2, devices=jax.devices()[:8])
    tree = {
        "big": jax.ShapeDtypeStruct((1024, 2048), jnp.float32),  # 8 MiB: shard the largest axis
        "odd": jax.ShapeDtypeStruct((1025, 1023), jnp.float32),  # no divisible axis: replicate
        "small": jax.ShapeDtypeStruct((16, 16), jnp.float32),
    }
    s = shd.fsdp_sharding(tree, mesh)
    assert s["big"].spec == jax.sharding.PartitionSpec(None, "fsdp")
    assert s["odd"].spec == jax.sharding.PartitionSpec()
    assert s["small"].spec == jax.sharding.PartitionSpec()
    with pytest.raises(ValueError, match="divisor"):
        shd.make_mesh(3)


@pytest.mark.slow
def test_sharded_step_equals_single_device():
    assert jax.device_count() == 8, "tests/conftest.py sets 8 CPU devices"
    results = []
    for mesh in (shd.make_mesh(1, devices=jax.devices()[:1]), shd.make_mesh(2)):
        state, step, _ = setup_stage("zm", mesh, min_bytes=0, ema=0.9, phase=losses.Phase(counterfactual=True))
        with jax.set_mesh(mesh):
            for i in range(2):
                state, metrics = step(state, shd.shard_batch(h.make_batch(i), mesh), jax.random.key(3))
        results.append((jax.tree.map(np.asarray, state.params), jax.tree.map(np.asarray, state.ema_params), metrics))
        if mesh.size == 8:
            kernel = state.params["expert_in"]["kernel"]
            assert len(kernel.sharding.device_set) == 8 and kernel.sharding.spec != jax.sharding.PartitionSpec()
    (p1, e1, m1), (p8, e8, m8) = results
    jax.tree.map(functools.partial(np.testing.assert_allclose, rtol=2e-5, atol=2e-6), p1, p8)
    jax.tree.map(functools.partial(np.testing.assert_allclose, rtol=2e-5, atol=2e-6), e1, e8)
    np.testing.assert_allclose(float(m1["loss"]), float(m8["loss"]), rtol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["zt", "zm", "b1", "b2"])
def test_loss_falls(stage):
    mesh = shd.make_mesh(1, devices=jax.devices()[:1])
    state, step, _ = setup_stage(stage, mesh, lr=3e-3, steps=100)
    batches = [shd.shard_batch(h.make_batch(i, 16), mesh) for i in range(4)]
    hist = []
    with jax.set_mesh(mesh):
        for i in range(100):
            state, m = step(state, batches[i % 4], jax.random.key(0))
            hist.append(float(m["loss"]))
    first, last = np.mean(hist[:8]), np.mean(hist[-8:])
    # B1's targets carry unpredictable noise (random slow history), so its floor is higher.
    assert last < {"b1": 0.8}.get(stage, 0.7) * first, (stage, first, last)


@pytest.mark.parametrize("stage", ["zt", "zm", "b1", "b2"])
def test_real_model_stage_masks_match_optimizer_state(stage):
    from amc_jax.nn.config import get_variant
    from amc_jax.nn.policy import model_from_config
    from amc_jax.nn.policy import policy_param_shapes
    from amc_jax.training import stages

    shapes = policy_param_shapes(model_from_config(get_variant("tiny")))
    mask = stages.trainable_mask(shapes, stage)
    opt_shapes = jax.eval_shape(optim.make_optimizer(1e-3, mask).init, shapes)
    adam = next(
        s
        for s in jax.tree.leaves(opt_shapes, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))
        if isinstance(s, optax.ScaleByAdamState)
    )
    mu = [x for x in jax.tree.leaves(adam.mu) if hasattr(x, "shape")]
    n_scalars = sum(int(np.prod(x.shape)) for x in mu)
    assert n_scalars == stages.count_by_stage(shapes)[stage]["trainable"]
    assert len(mu) == sum(jax.tree.leaves(mask))


def test_logged_metrics_are_the_interval_mean():
    """The loop logs the mean of each key over the steps that report it, and a NaN anywhere stays visible."""
    import math

    from amc_jax.training.loop import _window_mean

    w = [{"loss": 1.0, "lr": 0.1}, {"loss": 3.0, "lr": 0.3, "cf": 2.0}]
    assert _window_mean(w) == {"loss": 2.0, "lr": 0.2, "cf": 2.0}
    assert math.isnan(_window_mean([{"loss": 1.0}, {"loss": float("nan")}])["loss"])
