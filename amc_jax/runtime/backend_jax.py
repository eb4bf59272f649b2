"""The JAX backend of the runtime session: a flax model's route functions, jitted once, on numpy inputs.

Every route is run as the route registry (`amc_jax.nn.routes`) describes it, with no route branch here: `encode`
(one VLM pass; RSS two, over the prompt's and the null prompt's prefixes), the route's `condition` over this
backend's kernels (`force_correct`: AMC's z_exec from the fixed z_M; `refuse`: ForceVLA's fusion refreshed with the
newest wrench), and `sample` / `guided_sample` (one RTC-clamped Euler integrator). The same jitted functions serve
the in-process policy (`amc_jax.eval.policy.InferencePolicy`, whose `encode_fn` / `sample_fn` / `force_fn` /
`refuse_fn` they are), its RTC runner and the policy server, so a served checkpoint samples exactly what the
in-process policy samples.

Every jitted function is pure (params and all inputs are arguments); RTC offsets are traced (one compile for every
offset).

Axis legend: B batch, H horizon (50), A model action width (32), Z latent width, W 120 Hz samples, C force
channels, arm axis 2 = [right, left].
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from amc_jax.conventions import FAST_SAMPLES
from amc_jax.conventions import RTC_OFFSETS
from amc_jax.conventions import SLOW_SAMPLES
from amc_jax.conventions import STATE_DIM
from amc_jax.data import chunks
from amc_jax.nn.forcevla import current_wrench
from amc_jax.nn.pi05 import Observation
from amc_jax.nn.routes import canonical_route
from amc_jax.nn.routes import get_route
from amc_jax.runtime.session import SessionSpec

__all__ = ["InferenceConfig", "JaxBackend"]


@dataclasses.dataclass(frozen=True)
class InferenceConfig:
    """What inference needs beyond the model: the data conventions the checkpoint was trained with."""

    action_mode: str = "delta"  # "absolute" | "delta" (SPEC section 1)
    state_dim: int = STATE_DIM
    num_steps: int = 10  # Euler steps (SPEC section 1)
    images: str = "full"  # "full" | "drop" | "mask" (AMCPolicy.encode)
    use_force: bool = True  # False: the force route is disabled (z = z_M)
    rtc_offsets: tuple[int, ...] = RTC_OFFSETS
    normalize_wrench: bool = True
    discrete_state: bool = True  # the pi0.5 prompt carries the discretized state
    route: str = "amc"  # TrainConfig.route of the checkpoint: "amc" | "plain" | "forcevla" (amc_jax.nn.routes)
    guidance: float | None = None  # route plain: RSS guided sampling at this gamma (None: the plain sampler)
    # force windows of the models without a ForceConfig (ForceVLA): the training data's layout
    slow_samples: int = SLOW_SAMPLES
    fast_samples: int = FAST_SAMPLES
    wrench_channels: int = 22

    def __post_init__(self):
        chunks.check_action_mode(self.action_mode)
        try:
            object.__setattr__(self, "route", canonical_route(self.route))
        except ValueError as e:
            raise ValueError(f"InferenceConfig.route: {e}") from None
        get_route(self.route).check_guidance(self.guidance, "InferenceConfig.guidance")
        if self.num_steps < 1:
            raise ValueError(f"InferenceConfig.num_steps must be >= 1, got {self.num_steps}")
        if self.images not in ("full", "drop", "mask"):
            raise ValueError(f"InferenceConfig.images must be full|drop|mask, got {self.images!r}")
        offs = tuple(int(o) for o in self.rtc_offsets)
        if not offs or offs[0] != 0 or list(offs) != sorted(set(offs)):
            raise ValueError(f"rtc_offsets must start at 0 and increase strictly, got {self.rtc_offsets}")
        object.__setattr__(self, "rtc_offsets", offs)


def _force_correct(model, params, z_m, slow, fast, valid, offset):
    return model.apply({"params": params}, z_m, slow, fast, valid, offset, method="force_correct")[1]


def _refuse(model, params, prefix, wrench):
    return model.apply({"params": params}, prefix, wrench, method="refuse")


class JaxBackend:
    """`runtime.session.Backend` (and the route's `RouteKernels`) over a flax model of `cfg.route`."""

    name = "jax"

    def __init__(self, model, params, cfg: InferenceConfig, *, compiler_options: dict | None = None):
        """compiler_options go to every jax.jit (tests pass a low XLA optimization level to compile fast on CPU)."""
        self.model, self.cfg = model, cfg
        self.route = cfg.route  # the registry name
        rd = self.route_def = get_route(cfg.route)
        rd.check_model(model)
        self.params = jax.device_put(params)  # once: not re-transferred at every call
        if rd.latent:  # the AMC force route reads the windows its ForceConfig was trained on
            fc = model.force_config
            self.slow_samples, self.fast_samples, self.channels = fc.slow_samples, fc.fast_samples, fc.channels
        else:
            c = cfg
            self.slow_samples, self.fast_samples, self.channels = c.slow_samples, c.fast_samples, c.wrench_channels
        n, images = cfg.num_steps, cfg.images
        jit = self.jit = functools.partial(jax.jit, compiler_options=compiler_options)
        # encode(params, obs, force, null_obs) -> (prefix, z_M or None); sample_fn(params, prefix, z, noise,
        # rtc_prefix, offset) -> model-space actions
        if cfg.guidance is None:
            self._encode = jit(lambda p, o, f, u: rd.encode(model, p, o, images, f))
            self.sample_fn = jit(lambda p, pre, z, x0, rp, off: rd.sample(model, p, pre, z, x0, rp, off, n))
        else:
            g = float(cfg.guidance)

            def encode_two(p, o, f, u):  # RSS: the prompt's and the null prompt's prefixes, no latent
                return (rd.encode(model, p, o, images, f)[0], rd.encode(model, p, u, images, f)[0]), None

            self._encode = jit(encode_two)
            self.sample_fn = jit(lambda p, pre, z, x0, rp, off: rd.guided_sample(model, p, pre, z, x0, rp, off, n, g))
        self.force_fn = jit(functools.partial(_force_correct, model)) if rd.latent else None
        self.refuse_fn = jit(functools.partial(_refuse, model)) if rd.force_token else None

    def encode_fn(self, params, obs: Observation, force: tuple | None = None, null_obs: Observation | None = None):
        """(prefix, z_M or None) of a model `Observation`, jitted. The force (normalized windows of offset 0) is
        passed on only to a route whose encode reads it (`force_token`): the others compile one program either way.
        """
        return self._encode(params, obs, force if self.route_def.force_token else None, null_obs)

    def session_spec(self) -> SessionSpec:
        """What `runtime.session.Session` needs to know of this model and its data conventions."""
        c, mc = self.cfg, self.model.config
        return SessionSpec(
            state_dim=c.state_dim, model_action_dim=mc.action_dim, horizon=mc.action_horizon,
            image_size=mc.image_size, rtc_offsets=c.rtc_offsets, action_mode=c.action_mode,
            use_force=c.use_force and self.route_def.uses_force, normalize_wrench=c.normalize_wrench,
            slow_samples=self.slow_samples, fast_samples=self.fast_samples, channels=self.channels,
            guided=c.guidance is not None, discrete_state=c.discrete_state,
        )  # fmt: skip

    # ------------------------------------------------------------------ the route's kernels (RouteKernels)
    def force_correct(self, z_m, force: tuple, offset: int) -> jax.Array:
        slow, fast, valid = (jnp.asarray(x) for x in force)
        return self.force_fn(self.params, z_m, slow, fast, valid, jnp.full((z_m.shape[0],), offset, jnp.int32))

    def refuse(self, prefix, force: tuple):
        # at an RTC update: the newest sample of the fast window (frame anchor + offset), both arms
        return self.refuse_fn(self.params, prefix, current_wrench(jnp.asarray(force[1])))

    # ------------------------------------------------------------------ Backend
    def encode(self, batch: dict, null_batch: dict | None, force: tuple | None):
        null_obs = Observation.from_batch(null_batch) if self.cfg.guidance is not None else None
        return jax.block_until_ready(self.encode_fn(self.params, Observation.from_batch(batch), force, null_obs))

    def condition(self, prefix, z_m, force: tuple | None, offset: int):
        return jax.block_until_ready(self.route_def.condition(self, prefix, z_m, force, offset))

    def denoise(self, prefix, z, noise: np.ndarray, rtc_prefix: np.ndarray, offset: int) -> np.ndarray:
        x = self.sample_fn(self.params, prefix, z, jnp.asarray(noise), jnp.asarray(rtc_prefix),
                           jnp.full((noise.shape[0],), offset, jnp.int32))  # fmt: skip
        return np.asarray(x)
