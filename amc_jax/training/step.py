"""The pure training step and its jitted, sharded form.

`train_step(state, batch, rng, *, model, stage_cfg)` differentiates the stage objective with respect to the trainable
leaves only (the frozen ones enter as constants, so no gradient memory is spent on them), applies the masked AdamW
(frozen leaves get a zero update and, to keep them bit-identical, are taken from the old state), updates the EMA and
returns metrics: loss and each term, gradient / parameter / update global norms (trainable leaves), the
learning rate of this step and the `nonfinite` flag (a non-finite loss, gradient norm or parameter norm). The rng is
folded with the step, so a resumed run draws the same noise as an uninterrupted one.

z_M sub-phases (issue 28): with `StageStep.cf_from` / `stabilize_from` the phase is computed from the traced step
(`state.step >= cf_from`), so one compiled program serves the whole stage (the branches are `lax.cond`s); a static
`StageStep.phase` alone still selects the branch while tracing (one program per phase).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax

from amc_jax.training import losses
from amc_jax.training import optim
from amc_jax.training import sharding as shd
from amc_jax.training.model_view import Policy
from amc_jax.training.state import TrainState
from amc_jax.typing import PRNGKey
from amc_jax.typing import PyTree

__all__ = ["NONFINITE", "StageStep", "jit_train_step", "train_step"]

NONFINITE = "nonfinite"  # metrics key: True when this step's loss, gradient norm or new parameter norm is not finite


@dataclasses.dataclass(frozen=True)
class StageStep:
    """What one stage's step needs besides the state: objective, trainable mask, lr for logging, z_M sub-phase."""

    loss: losses.LossConfig
    mask: PyTree = dataclasses.field(compare=False)  # bool pytree with the params' structure
    lr_fn: Callable[[jax.Array], jax.Array] = dataclasses.field(compare=False, default=lambda step: jnp.zeros(()))
    phase: losses.Phase = losses.Phase()
    route: str = "amc"  # TrainConfig.route: "amc" objectives, or the plain flow loss of the baselines
    cf_from: int | None = None  # z_M: first step of the final continuation (traced: same program before and after)
    stabilize_from: int | None = None  # z_M: first step of the final stabilization (traced)

    def phase_at(self, step: jax.Array) -> losses.Phase:
        """The sub-phase of `step`: the static `phase`, or-ed with the traced step thresholds that are set."""

        def flag(static: bool, start: int | None):
            return static if start is None else jnp.logical_or(static, step >= start)

        return losses.Phase(
            counterfactual=flag(self.phase.counterfactual, self.cf_from),
            stabilize=flag(self.phase.stabilize, self.stabilize_from),
        )


def _split(params, mask):
    leaves, treedef = jax.tree.flatten(params)
    mleaves = jax.tree.leaves(mask)
    if len(mleaves) != len(leaves):
        raise ValueError(f"the trainable mask has {len(mleaves)} leaves, the params {len(leaves)}")
    return leaves, [bool(m) for m in mleaves], treedef


def train_step(
    state: TrainState, batch: dict, rng: PRNGKey, *, model: Policy, stage_cfg: StageStep
) -> tuple[TrainState, dict]:
    """One optimizer update of the stage objective (pure; jit it with `jit_train_step`)."""
    rng = jax.random.fold_in(rng, state.step)
    phase = stage_cfg.phase_at(state.step)
    leaves, mleaves, treedef = _split(state.params, stage_cfg.mask)
    trainable = [x for x, m in zip(leaves, mleaves) if m]

    def merge(train_leaves):
        it = iter(train_leaves)
        return jax.tree.unflatten(treedef, [next(it) if m else x for x, m in zip(leaves, mleaves)])

    def loss_fn(train_leaves):
        return losses.stage_loss(model, merge(train_leaves), batch, rng, stage_cfg.loss, phase, stage_cfg.route)

    (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(trainable)
    git = iter(grads)
    full_grads = jax.tree.unflatten(treedef, [next(git) if m else jnp.zeros_like(x) for x, m in zip(leaves, mleaves)])
    updates, opt_state = state.tx.update(full_grads, state.opt_state, state.params)
    new_params = optax.apply_updates(state.params, updates)
    new_leaves = jax.tree.leaves(new_params)
    new_params = jax.tree.unflatten(treedef, [n if m else x for n, x, m in zip(new_leaves, leaves, mleaves)])

    ema = state.ema_params
    if state.ema_decay is not None:
        ema = optim.ema_update(ema, new_params, state.ema_decay)

    upd_train = [u for u, m in zip(jax.tree.leaves(updates), mleaves) if m]
    metrics = dict(metrics)
    metrics.update(
        loss=loss,
        grad_norm=optax.global_norm(grads),
        param_norm=optax.global_norm([x for x, m in zip(new_leaves, mleaves) if m]),
        update_norm=optax.global_norm(upd_train),
        lr=jnp.asarray(stage_cfg.lr_fn(state.step), jnp.float32),
    )
    # On-device health flag, read by the loop where it syncs anyway (log and save steps): a parameter norm that
    # overflows float32 counts as non-finite, so a blown-up step is caught before its parameters are saved.
    metrics[NONFINITE] = ~(
        jnp.isfinite(loss) & jnp.isfinite(metrics["grad_norm"]) & jnp.isfinite(metrics["param_norm"])
    )
    new_state = state.replace(step=state.step + 1, params=new_params, opt_state=opt_state, ema_params=ema)
    return new_state, metrics


def jit_train_step(
    model: Policy,
    stage_cfg: StageStep,
    mesh: jax.sharding.Mesh,
    state_sharding: TrainState,
    batch_example: dict | None = None,
    compiler_options: dict | None = None,
):
    """`train_step` jitted with the state's shardings in and out, the batch over ('data', 'fsdp'), the rng
    replicated, and the state donated. Call it inside `jax.set_mesh(mesh)`. `compiler_options` go to XLA (e.g.
    {"xla_backend_optimization_level": 0} compiles the tiny model several times faster on CPU)."""
    step = functools.partial(train_step, model=model, stage_cfg=stage_cfg)
    data_sharding = shd.batch_sharding(mesh, batch_example) if batch_example is not None else shd.batch_sharding(mesh)
    return jax.jit(
        step,
        in_shardings=(state_sharding, data_sharding, shd.replicated(mesh)),
        out_shardings=(state_sharding, shd.replicated(mesh)),
        donate_argnums=(0,),
        compiler_options=compiler_options,
    )
