"""TrainState and its sharded initialization, with an optional partial load of earlier parameters.

`init_train_state`: `jax.eval_shape(init)` gives the state's shapes without allocating, `fsdp_sharding` turns them
into shardings, and `jax.jit(init, out_shardings=...)` materializes every leaf directly in its shard. A partial
parameter tree (`init_from`: the previous stage's params, or openpi params loaded by `amc_jax.weights`) replaces the
matching leaves inside the same jit, so replaced random inits are dead code; every loaded leaf must match the
model's shape (a mismatch names the path and both shapes), loaded leaves are cast to the model's dtype, and paths
the model does not have are reported as an error (naming the checkpoint's likely origin: another route or
variant) unless `allow_unused=True` (a Python-API option; the command line has no way to ignore them).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from amc_jax.paths import flatten
from amc_jax.paths import unflatten
from amc_jax.training import sharding as shd
from amc_jax.typing import Params
from amc_jax.typing import PRNGKey
from amc_jax.typing import PyTree

__all__ = ["TrainState", "abstract_train_state", "init_train_state"]


@struct.dataclass
class TrainState:
    # Pytree nodes: a TrainState-shaped tree also carries ShapeDtypeStructs, shardings, numpy leaves or jax's
    # UnspecifiedValue in place of None (abstract state, state sharding, device_get, jit's sharding prefix trees), so
    # their annotations name the node (PyTree), and the comment says what a live state holds.
    step: PyTree  # int32 scalar
    params: PyTree  # Params
    opt_state: PyTree  # optax state (optax.OptState is an alias jaxtyping cannot resolve at run time)
    ema_params: PyTree  # Params, or None without EMA
    tx: optax.GradientTransformation = struct.field(pytree_node=False)
    ema_decay: float | None = struct.field(pytree_node=False, default=None)


def _check_partial(shapes: dict, loaded: dict, allow_unused: bool, source: str) -> dict:
    unused = sorted(set(loaded) - set(shapes))
    if unused and not allow_unused:
        raise ValueError(
            f"{source}: {len(unused)} parameter(s) not in the model, e.g. {unused[:5]} "
            "(they come from another model: is init_from / openpi_params a checkpoint of this route and "
            "model_variant?)"
        )
    used = {}
    for path, x in loaded.items():
        if path not in shapes:
            continue
        if tuple(np.shape(x)) != tuple(shapes[path].shape):
            raise ValueError(
                f"{source}: parameter {path!r} has shape {tuple(np.shape(x))}, the model expects "
                f"{tuple(shapes[path].shape)}"
            )
        used[path] = x
    return used


def _make_init(init_params, tx, ema_decay, flat_shapes):
    def init(rng, partial):
        flat = flatten(init_params(rng))
        for path, x in partial.items():
            flat[path] = jnp.asarray(x, flat_shapes[path].dtype)
        params = unflatten(flat)
        return TrainState(
            step=jnp.zeros((), jnp.int32),
            params=params,
            opt_state=tx.init(params),
            ema_params=jax.tree.map(jnp.copy, params) if ema_decay is not None else None,
            tx=tx,
            ema_decay=ema_decay,
        )

    return init


def abstract_train_state(
    init_params: Callable[[PRNGKey], Params],
    tx: optax.GradientTransformation,
    mesh: jax.sharding.Mesh,
    *,
    ema_decay: float | None = None,
    min_fsdp_bytes: int = shd.MIN_FSDP_BYTES,
) -> tuple[TrainState, TrainState]:
    """(TrainState of ShapeDtypeStructs carrying their shardings, TrainState of shardings); allocates nothing.

    The restore target when resuming from a checkpoint."""
    rng = jax.random.key(0)
    flat_shapes = flatten(jax.eval_shape(init_params, rng))
    shape = jax.eval_shape(_make_init(init_params, tx, ema_decay, flat_shapes), rng, {})
    sharding = shd.fsdp_sharding(shape, mesh, min_fsdp_bytes)
    like = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), shape, sharding)
    return like, sharding


def init_train_state(
    init_params: Callable[[PRNGKey], Params],
    tx: optax.GradientTransformation,
    rng: PRNGKey,
    mesh: jax.sharding.Mesh,
    *,
    ema_decay: float | None = None,
    init_from: Params | None = None,
    allow_unused: bool = False,
    init_from_name: str = "init_from",
    min_fsdp_bytes: int = shd.MIN_FSDP_BYTES,
    compiler_options: dict | None = None,
) -> tuple[TrainState, TrainState]:
    """Build the sharded TrainState; returns (state, state_sharding) (the latter a TrainState of NamedShardings)."""
    param_shapes = jax.eval_shape(init_params, rng)
    flat_shapes = flatten(param_shapes)
    partial = _check_partial(flat_shapes, flatten(init_from), allow_unused, init_from_name) if init_from else {}
    init = _make_init(init_params, tx, ema_decay, flat_shapes)
    state_shape = jax.eval_shape(init, rng, {k: flat_shapes[k] for k in partial})
    state_sharding = shd.fsdp_sharding(state_shape, mesh, min_fsdp_bytes)
    flat_sharding = flatten(state_sharding.params)
    partial_sharding = {k: flat_sharding[k] for k in partial}
    partial = {k: jax.device_put(np.asarray(v), partial_sharding[k]) for k, v in partial.items()}
    jinit = jax.jit(
        init,
        in_shardings=(shd.replicated(mesh), partial_sharding),
        out_shardings=state_sharding,
        compiler_options=compiler_options,
    )
    with jax.set_mesh(mesh):
        state = jinit(rng, partial)
    return state, state_sharding
