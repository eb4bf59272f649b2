"""Per-stage training objectives of the AMC recipe (paper Sec. Method, SPEC section 3).

  z_T   eq. (zt):  L_FM^DCT + 0.10 sum_a L_2way^a (eq. twoway) + 0.10 sum_a L_Top2^a (eq. top2-cosine), images dropped
  z_M   flow loss + 0.05 cos(d_M, sg d_T) + 0.015 Top-5 weighted cosine (drop rows) + 0.005 free-cone hinge on
        angle(z_M, d_M); final continuation adds 0.10 L_cf (eq. counterfactual, `counterfactual_loss`); final
        stabilization conditions on sg(teacher) directions with predicted tangent detail
  B1    smooth L1 of the force predictor's future 120 Hz wrench increments (Sec. Force-Responsive Latent Modulation)
  B2    flow loss on the unexecuted suffix at one RTC offset per example, conditioned on z_exec (eq. force),
        + 0.005 free-cone hinge on angle(z_exec, z_M)

Baselines (`TrainConfig.route` "plain" / "forcevla"): `flow_loss`, the plain flow-matching objective of the stage
(z_T: the DCT target on `flow_mask`, vision withheld; z_M: the actions, full observation) with no latent (z = None).

Flow matching is `amc_jax.ops.flow` (SPEC section 1, openpi): t=1 noise, t=0 data, x_t = t noise + (1 - t) a
(`interpolate`), target u = noise - a (`velocity_target`), t ~ Beta(1.5, 1) * 0.999 + 0.001 (`sample_time`). The loss
terms of the paper are the ops of `amc_jax.ops.losses` and `amc_jax.ops.sphere`.

The network is reached only through `amc_jax.training.model_view.Policy`. The free-cone hinges take their cap from
the policy (`policy.theta_max` for z_M, `policy.force_theta_max` for B2): the bound the model's own spherical update
applies, set once per run in `TrainConfig.model` (there is no separate loss knob for it).

One module per stage (`zt`, `zm`, `b1`, `b2`; `baseline` holds `flow_loss`), their settings in `config`, what they
share in `terms`; this package re-exports the public names and dispatches by stage (`stage_loss`).

Averaging: every term is a mean over the elements (or rows) it is defined on, with an empty set contributing 0;
per-arm terms are summed over the two arms as in eq. (zt).

Axis legend: B batch, H action horizon, A action dim (32), Z latent width, M atoms (13), W 120 Hz wrench samples,
C wrench channels; the arm axis (size 2) is ordered [right, left].
"""

from __future__ import annotations

from jaxtyping import Array

from amc_jax.conventions import STAGES
from amc_jax.nn.routes import get_route
from amc_jax.training.losses.b1 import b1_future_target
from amc_jax.training.losses.b1 import b1_loss
from amc_jax.training.losses.b1 import smooth_l1
from amc_jax.training.losses.b2 import b2_loss
from amc_jax.training.losses.baseline import flow_loss
from amc_jax.training.losses.config import CF_METRICS
from amc_jax.training.losses.config import TEACHERS
from amc_jax.training.losses.config import LossConfig
from amc_jax.training.losses.config import Phase

# the private helpers tests and docs reach through this package
from amc_jax.training.losses.terms import _arm_channel_mask as _arm_channel_mask
from amc_jax.training.losses.terms import _flow_mask as _flow_mask
from amc_jax.training.losses.terms import cosine_distance
from amc_jax.training.losses.terms import masked_mean
from amc_jax.training.losses.zm import counterfactual_loss
from amc_jax.training.losses.zm import zm_loss
from amc_jax.training.losses.zt import zt_loss
from amc_jax.training.model_view import Policy
from amc_jax.typing import Params
from amc_jax.typing import PRNGKey

__all__ = [
    "CF_METRICS",
    "STAGES",
    "TEACHERS",
    "LossConfig",
    "Phase",
    "b1_future_target",
    "b1_loss",
    "b2_loss",
    "cosine_distance",
    "counterfactual_loss",
    "flow_loss",
    "masked_mean",
    "smooth_l1",
    "stage_loss",
    "zm_loss",
    "zt_loss",
]


def stage_loss(
    policy: Policy,
    params: Params,
    batch: dict,
    rng: PRNGKey,
    cfg: LossConfig,
    phase: Phase = Phase(),  # noqa: B008 - frozen, so one shared default is safe
    route: str = "amc",
) -> tuple[Array, dict]:
    """Dispatch to the objective of `cfg.stage` (route amc) or the plain `flow_loss` (baseline routes)."""
    r = get_route(route)  # raises for an unknown route, listing the known ones
    if not r.amc_objectives:
        route = r.name
        if not phase.is_off:
            raise ValueError(f"route {route!r} has no z_M sub-phases, got {phase}")
        return flow_loss(policy, params, batch, rng, cfg)
    if cfg.stage == "zt":
        return zt_loss(policy, params, batch, rng, cfg)
    if cfg.stage == "zm":
        return zm_loss(policy, params, batch, rng, cfg, phase)
    if cfg.stage == "b1":
        return b1_loss(policy, params, batch, rng, cfg)
    return b2_loss(policy, params, batch, rng, cfg)
