"""The route registry: what each `TrainConfig.route` builds, trains, encodes, conditions and samples (one object per
route).

route     model                               parameter groups it owns              stages     the wrench enters
--------  ----------------------------------  ------------------------------------  ---------  ---------------------
amc       AMCPolicy (atomic + force routes)   every group                           zt zm b1   z_exec = S(z_M, z_F)
                                                                                    b2
plain     PlainPolicy (plain pi0.5 backbone)  vlm action_expert                     zt zm      never
forcevla  ForceVLA (late force fusion)        vlm action_expert force_adapter       zm (+ its  the prefix fusion's
                                                                                    fusion)    force token

Every module that depends on the route asks this registry (`get_route(name)`) instead of comparing names or branching
on what a route supports: the trainer, the evaluation and the tools build the model with `build_model`;
`amc_jax.training.stages.route_mask` builds the stage masks from `groups`, `stages` and `extra_trainable` (the group
names of `training.stages.GROUPS`; nn sits below training, so the registry holds names only); the objectives pick
their family with `amc_objectives`; inference (`amc_jax.runtime`) encodes with `encode`, conditions each RTC step
with `condition`, samples every route with `sample` (one RTC-clamped Euler integrator,
`amc_jax.ops.flow.euler_integrate`) and a guided route with `guided_sample`; `check_guidance` is the one rule that
RSS guidance needs a route with a guided sampler.

`condition` is backend-neutral: it decides what the wrench does at an RTC step and calls the backend's kernels for
it (`RouteKernels`: the JAX backend's jitted functions, or the torch port's), so the JAX and torch backends do not
branch on the route themselves.

"none" is the name "plain" had before (configs, `--set route=none`, checkpoint config assets): `canonical_route`
maps it, so those still load; an unknown name is an error listing the known ones.

Axis legend: B batch, S prefix tokens, H action horizon, A action dim (32), Z latent width, W 120 Hz samples,
C wrench channels; the arm axis (size 2) is [right, left].
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any
from typing import NamedTuple
from typing import Protocol

from jaxtyping import Array
from jaxtyping import ArrayLike
from jaxtyping import Float
from jaxtyping import Int

from amc_jax.conventions import STAGES
from amc_jax.nn.config import ModelOptions
from amc_jax.nn.config import get_variant
from amc_jax.nn.forcevla import ForceVLA
from amc_jax.nn.forcevla import current_wrench
from amc_jax.nn.forcevla import forcevla_from_variant
from amc_jax.nn.pi05 import Observation
from amc_jax.nn.pi05 import init_params
from amc_jax.nn.pi05 import param_shapes
from amc_jax.nn.policy import AMCPolicy
from amc_jax.nn.policy import PlainPolicy
from amc_jax.nn.policy import init_policy_params
from amc_jax.nn.policy import model_from_config
from amc_jax.nn.policy import policy_param_shapes
from amc_jax.ops.flow import euler_integrate
from amc_jax.ops.flow import guided_velocity

__all__ = [
    "FORCEVLA_FORCE_DIM",
    "ROUTES",
    "ROUTE_ALIASES",
    "RSS_GAMMA",
    "RSS_PROMPT_DROPOUT",
    "BuiltModel",
    "Route",
    "RouteKernels",
    "build_model",
    "canonical_route",
    "get_route",
    "guided_sample",
    "sample",
]

FORCEVLA_FORCE_DIM = 12  # ForceVLA's force token: the current wrench of both arms, [right, left] x 6
# The RSS recipe on the plain route (configs/baseline_rss.py, amc_jax.eval.baselines)
RSS_PROMPT_DROPOUT = 0.1  # RSS `Pi0CFGConfig(cfg_dropout=0.1)`
RSS_GAMMA = 1.25  # RSS paper's best guidance scale for pi0.5 (10 denoising steps)

# Names written before the rename, mapped to the route they meant.
ROUTE_ALIASES = {"none": "plain"}
_ALL_GROUPS = ("vlm", "action_expert", "atomic", "codebook", "force_encoder", "force_adapter", "force_predictor")


def sample(
    model,
    params,
    prefix,
    z: Float[ArrayLike, "B 2 Z"] | None,
    noise: Float[ArrayLike, "B H A"],
    rtc_prefix: Float[ArrayLike, "B H A"],
    rtc_offset: Int[ArrayLike, " B"] | Int[ArrayLike, ""],
    num_steps: int | Int[ArrayLike, ""],
) -> Float[Array, "B H A"]:
    """Every route's sampler on a cached prefix: the model's `denoise` (`ops.flow.euler_integrate` over its
    velocity), steps h < rtc_offset clamped to rtc_prefix; the offset is traced (one compile for every offset)."""
    return model.apply(
        {"params": params},
        prefix,
        z,
        noise,
        num_steps=num_steps,
        rtc_prefix=rtc_prefix,
        rtc_offset=rtc_offset,
        method="denoise",
    )


def guided_sample(
    model,
    params,
    prefixes: tuple,
    z: None,
    noise: Float[ArrayLike, "B H A"],
    rtc_prefix: Float[ArrayLike, "B H A"],
    rtc_offset: Int[ArrayLike, " B"] | Int[ArrayLike, ""],
    num_steps: int | Int[ArrayLike, ""],
    gamma: float | Float[ArrayLike, ""],
) -> Float[Array, "B H A"]:
    """RSS two-pass guided sampling on two cached prefixes (the route's `encode` of the prompt and of the null
    prompt, `prefixes` = (prompt, null)): at each Euler step `ops.flow.guided_velocity` of the two velocities, steps
    h < rtc_offset clamped to rtc_prefix as in `sample`. `model` has the `velocity(prefix, x, t)` surface
    (`amc_jax.nn.policy.PlainPolicy`); no latent (z None)."""
    del z
    if isinstance(num_steps, int) and num_steps < 1:
        raise ValueError(f"guided_sample: num_steps must be >= 1, got {num_steps}")
    prefix_cond, prefix_null = prefixes

    def velocity_fn(x, t):
        v_c = model.apply({"params": params}, prefix_cond, x, t, method="velocity")
        v_u = model.apply({"params": params}, prefix_null, x, t, method="velocity")
        return guided_velocity(v_c, v_u, gamma)

    return euler_integrate(velocity_fn, noise, num_steps, rtc_prefix=rtc_prefix, rtc_offset=rtc_offset)


# ------------------------------------------------------------------------------------------- encode (traced)
# encode(model, params, obs, images, force=None) -> (prefix, z_M or None). `force` is the normalized
# (wrench_slow, wrench_fast, fast_valid) of offset 0 (`amc_jax.runtime.inputs.force_arrays`), None without force input.
def _encode_amc(model, params, obs: Observation, images: str, force=None):
    del force  # the AMC force route acts on z_M after the encode (`condition`), not on the prefix
    prefix = model.apply({"params": params}, obs, images=images, method="encode")
    return prefix, model.apply({"params": params}, prefix, method="coordinates").z_M


def _encode_plain(model, params, obs: Observation, images: str, force=None):
    del force
    return model.apply({"params": params}, obs, images=images, method="encode"), None


def _encode_forcevla(model, params, obs: Observation, images: str, force=None):
    # the force token is the current wrench: the newest sample of the slow window (zeros without force input)
    wrench = None if force is None else current_wrench(force[0])
    return model.apply({"params": params}, obs, images=images, wrench=wrench, method="encode"), None


# ------------------------------------------------------------------------------------------- condition (host side)
class RouteKernels(Protocol):
    """What a backend computes for a route's `condition` (the JAX backend's jitted functions, the torch port's)."""

    def force_correct(self, z_m, force: tuple, offset: int):
        """AMC: z_exec = S(z_M, z_F; theta) from z_M and the normalized windows at RTC offset `offset`."""

    def refuse(self, prefix, force: tuple):
        """ForceVLA: the prefix with its fusion recomputed for the newest sample of the fast window."""


# condition(kernels: RouteKernels, prefix, z_m, force, offset) -> (prefix, z) at RTC offset `offset` (0: the
# chunk, > 0: an update); force None: the force route is off or the route has none.
def _condition_amc(kernels, prefix, z_m, force, offset: int):
    # from the horizon's FIXED nominal z_M, never from the previous z_exec: the correction does not accumulate
    return prefix, (z_m if force is None else kernels.force_correct(z_m, force, offset))


def _condition_plain(kernels, prefix, z_m, force, offset: int):
    del kernels, z_m, force, offset  # the wrench never enters; no latent
    return prefix, None


def _condition_forcevla(kernels, prefix, z_m, force, offset: int):
    del z_m
    if force is not None and offset > 0:  # at offset 0 the encode read the wrench already
        prefix = kernels.refuse(prefix, force)  # the fusion only: no second VLM pass
    return prefix, None


def _forcevla_encode_kwargs(batch: dict) -> dict:
    """ForceVLA's encode input from a training batch: the current wrench (newest slow-window sample, both arms)."""
    if "wrench_slow" not in batch:
        raise KeyError(f"route 'forcevla' needs batch key 'wrench_slow' (its force token); batch has {sorted(batch)}")
    return {"wrench": current_wrench(batch["wrench_slow"])}


@dataclasses.dataclass(frozen=True)
class Route:
    """One route: its network, the parameter groups and stages it trains, and its inference behaviour.

    build(variant, options=None, **overrides) -> model (options: `ModelOptions`, the AMC theta_max bounds);
    init(model, rng) -> params; shapes(model) -> ShapeDtypeStruct tree.
    encode(model, params, obs, images, force=None) -> (prefix, z_M or None): one VLM pass, traced (the force is
    read by routes with `force_token` only). condition(kernels, prefix, z_m, force, offset) -> (prefix, z): what
    the wrench does at an RTC step (host side, over a backend's `RouteKernels`). sample: `routes.sample` (the same
    for every route). guided_sample: the RSS sampler over two prefixes (`routes.guided_sample`), None for a route
    without guidance. encode_kwargs(batch): the module encode's extra training inputs (ForceVLA: the current
    wrench), None when there are none.
    """

    name: str
    model_class: type
    build: Callable[..., Any]
    init: Callable[[Any, Any], dict]
    shapes: Callable[[Any], dict]
    groups: tuple[str, ...]  # parameter groups (training.stages.GROUPS) the model has
    stages: tuple[str, ...]  # training stages the route trains
    extra_trainable: tuple[str, ...] = ()  # groups trained on top of the stage whitelist (ForceVLA's fusion)
    amc_objectives: bool = False  # True: the stage objectives of the paper; False: the plain flow loss (baselines)
    latent: bool = False  # z_M and the AMC force correction exist (z_override, latent and force protocols)
    force_token: bool = False  # the current wrench enters through the encode (ForceVLA's fusion token)
    encode: Callable[..., tuple] = _encode_plain
    condition: Callable[..., tuple] = _condition_plain
    sample: Callable[..., Any] = sample
    guided_sample: Callable[..., Any] | None = None  # RSS two-pass guided sampling (prompt and null-prompt prefixes)
    encode_kwargs: Callable[[dict], dict] | None = None

    @property
    def uses_force(self) -> bool:
        """The wrench history reaches the actions (AMC's force route or ForceVLA's token)."""
        return self.latent or self.force_token

    @property
    def guidance(self) -> bool:
        """RSS guided sampling exists for this route."""
        return self.guided_sample is not None

    def check_guidance(self, guidance: float | None, what: str = "guidance") -> None:
        """Raise unless `guidance` is None or this route has a guided sampler (the one statement of the rule)."""
        if guidance is not None and not self.guidance:
            need = " or ".join(repr(r.name) for r in ROUTES.values() if r.guidance)
            raise ValueError(f"{what} (RSS guided sampling) needs route {need}, got route {self.name!r}")

    def check_stage(self, stage: str) -> None:
        if stage not in self.stages:
            raise ValueError(f"route {self.name!r} trains stages {self.stages} only, got stage {stage!r}")

    def check_model(self, model) -> None:
        """Raise unless `model` is the network this route builds."""
        if not isinstance(model, self.model_class):
            raise TypeError(
                f"route {self.name!r} needs a {self.model_class.__name__} model, got {type(model).__name__}"
            )


def _option_overrides(variant: str, options: ModelOptions | None, overrides: dict) -> dict:
    """The run's `ModelOptions` (remat policy, attention width / depth, state token) as variant overrides, under the
    caller's own overrides; every route's builder applies them."""
    if options is None:
        return overrides
    return {**options.variant_overrides(get_variant(variant)), **overrides}


def _build_amc(variant: str, options: ModelOptions | None = None, **overrides) -> AMCPolicy:
    return model_from_config(get_variant(variant, **_option_overrides(variant, options, overrides)), options=options)


# The baselines have no spherical update: the theta_max bounds of `options` do not apply to them (its remat and
# architecture fields do).
def _build_plain(variant: str, options: ModelOptions | None = None, **overrides) -> PlainPolicy:
    return PlainPolicy(get_variant(variant, amc_xattn=False, **_option_overrides(variant, options, overrides)))


def _build_forcevla(variant: str, options: ModelOptions | None = None, **overrides) -> ForceVLA:
    overrides = _option_overrides(variant, options, overrides)
    return forcevla_from_variant(variant, force_dim=FORCEVLA_FORCE_DIM, **overrides)


ROUTES: dict[str, Route] = {
    r.name: r
    for r in (
        Route(
            "amc",
            AMCPolicy,
            _build_amc,
            init_policy_params,
            policy_param_shapes,
            groups=_ALL_GROUPS,
            stages=STAGES,
            amc_objectives=True,
            latent=True,
            encode=_encode_amc,
            condition=_condition_amc,
        ),
        Route(
            "plain",
            PlainPolicy,
            _build_plain,
            init_params,
            param_shapes,
            groups=("vlm", "action_expert"),
            stages=("zt", "zm"),
            encode=_encode_plain,
            condition=_condition_plain,
            guided_sample=guided_sample,
        ),
        Route(
            "forcevla",
            ForceVLA,
            _build_forcevla,
            init_params,
            param_shapes,
            groups=("vlm", "action_expert", "force_adapter"),
            stages=("zm",),
            extra_trainable=("force_adapter",),
            force_token=True,
            encode=_encode_forcevla,
            condition=_condition_forcevla,
            encode_kwargs=_forcevla_encode_kwargs,
        ),
    )
}


def canonical_route(name: str) -> str:
    """The registry name of `name` ("none", the old name of "plain", maps to it); raises for an unknown route."""
    name = ROUTE_ALIASES.get(name, name)
    if name not in ROUTES:
        raise ValueError(f"unknown route {name!r}; known: {tuple(ROUTES)} (old names: {ROUTE_ALIASES})")
    return name


def get_route(name: str | Route) -> Route:
    """The `Route` of `name` (old names accepted, see `canonical_route`)."""
    if isinstance(name, Route):
        return name
    return ROUTES[canonical_route(name)]


class BuiltModel(NamedTuple):
    model: Any
    init: Callable[[Any], dict]  # rng -> params (jit it for speed)
    shapes: dict  # ShapeDtypeStruct tree, nothing allocated


def build_model(cfg) -> BuiltModel:
    """(model, init(rng) -> params, param shapes) of `cfg.route` on `cfg.model_variant`, checked against the data.

    `cfg` is an `amc_jax.training.train_config.TrainConfig` (read by attribute: nn sits below training): its route,
    model_variant, model (the theta_max bounds, `ModelOptions`; AMC only) and data.{image_size, vision,
    max_token_len}.
    """
    route = get_route(cfg.route)
    model = route.build(cfg.model_variant, options=getattr(cfg, "model", None))
    mc = model.config
    data = cfg.data
    if data.vision and tuple(data.image_size) != (mc.image_size, mc.image_size):
        raise ValueError(f"data.image_size {data.image_size} differs from the model's {mc.image_size}")
    if data.max_token_len != mc.max_token_len:
        raise ValueError(f"data.max_token_len {data.max_token_len} differs from the model's {mc.max_token_len}")
    return BuiltModel(model, lambda rng: route.init(model, rng), route.shapes(model))
