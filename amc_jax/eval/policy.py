"""The inference policy shared by closed-loop evaluation and a deployed robot, and its RTC runner.

`InferencePolicy.infer(obs_dict, prompt)` maps one raw observation (the simulator's / robot's dict: state (16,),
images {camera: uint8 (h, w, 3)}) and a prompt to an absolute joint-target chunk (H, 16) in the state layout:
normalize the state (quantile, no clip), resize the images, tokenize prompt + discretized state, sample the flow
(Euler, t = 1 -> 0), unnormalize and (delta mode) add the anchor state back (`amc_jax.data.output_actions`).

RTC (paper Sec. "Force-Responsive Latent Modulation", Fig. overview (d)): `RTCRunner.start` runs the VLM prefix ONCE
per 50-step horizon, reads z_M from the heads and samples the whole chunk at offset 0; `RTCRunner.update(i)` at
i = 10, 20, 30, 40 recomputes z_exec = S(z_M, z_F; pi/4) from the FIXED nominal z_M with the newest wrench (never from
the previous z_exec: the correction does not accumulate) and regenerates only the suffix h >= i, the executed prefix
h < i hard-clamped to the committed chunk (bit-identical), with the same initial noise as the cycle's first sample.

Routes (`InferenceConfig.route`, from the checkpoint's `TrainConfig.route`; the registry `amc_jax.nn.routes` says
what each supports, this module compares no route names): every route encodes with its `Route.encode` and samples
with `routes.sample` (one RTC-clamped Euler integrator, `amc_jax.ops.flow.euler_integrate`). "plain" samples the
plain pi0.5 backbone (`PlainPolicy`, no latent: z = None), with `guidance` = gamma the RSS two-pass guided sampler
over the prompt's and the null prompt's prefixes (the null prompt tokenized exactly as the training pipeline's
prompt dropout: task text "" + the discretized state); "forcevla" (`force_token`) feeds ForceVLA's force token the
current wrench (the newest sample of the slow window at a horizon start, of the fast window at an RTC update, whose
fusion is recomputed without another VLM pass), zeros when the force route is off or no history is given. z_M, the
force correction and the latent / force-ablation protocols exist for the route with a `latent` ("amc") only
(`require_amc` names the problem).

Every jitted function is pure (params and all inputs are arguments); the runner keeps the per-cycle values (prefix
cache, z_M, noise, committed chunk) as plain Python attributes between calls. The input assembly is plain numpy
(`amc_jax.runtime.inputs`: `observation_batch`, `force_arrays`), shared with the policy server's host side
(`amc_jax.serve.host`), and so is the wrench history (`amc_jax.runtime.history.WrenchHistory`).

Axis legend: B batch, H horizon (50), A action width (32), S state dims (16), Z latent width, W 120 Hz samples,
C force channels (6 or 6 + S), arm axis 2 = [right, left].
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from amc_jax.conventions import CAMERA_ALIASES
from amc_jax.conventions import FAST_SAMPLES
from amc_jax.conventions import RTC_OFFSETS
from amc_jax.conventions import SLOW_SAMPLES
from amc_jax.conventions import STATE_DIM
from amc_jax.data import chunks
from amc_jax.data import robot_layout
from amc_jax.data.norm import NormStats
from amc_jax.data.transforms import NULL_PROMPT
from amc_jax.data.transforms import output_actions
from amc_jax.nn.forcevla import current_wrench
from amc_jax.nn.pi05 import Observation
from amc_jax.nn.pi05 import Pi05
from amc_jax.nn.policy import ForceInputs
from amc_jax.nn.routes import Route
from amc_jax.nn.routes import canonical_route
from amc_jax.nn.routes import get_route
from amc_jax.runtime.history import WrenchHistory
from amc_jax.runtime.inputs import force_arrays
from amc_jax.runtime.inputs import observation_batch

# CAMERA_ALIASES, WrenchHistory, force_arrays and observation_batch live in amc_jax.conventions / amc_jax.runtime and
# are re-exported here for the callers that import them from the policy.
__all__ = [
    "CAMERA_ALIASES",
    "InferenceConfig",
    "InferencePolicy",
    "RTCRunner",
    "WrenchHistory",
    "force_arrays",
    "observation_batch",
]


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


# ------------------------------------------------------------------------------------------- pure functions
def _force(model, params, z_m, slow, fast, valid, offset):
    return model.apply({"params": params}, z_m, slow, fast, valid, offset, method="force_correct")[1]


def _refuse(model, params, prefix, wrench):
    return model.apply({"params": params}, prefix, wrench, method="refuse")


def _encode_guided(route: Route, model, images: str, params, obs: Observation, wrench, null_obs: Observation):
    """RSS: the route's encode of the prompt and of the null prompt (two prefixes, no latent)."""
    pre_c, _ = route.encode(model, params, obs, images, wrench)
    pre_u, _ = route.encode(model, params, null_obs, images, wrench)
    return (pre_c, pre_u), None


# ------------------------------------------------------------------------------------------- the policy
class InferencePolicy:
    """Raw observation + prompt -> absolute joint targets (H, 16); see the module docstring."""

    def __init__(
        self,
        model: Pi05,
        params,
        norm_stats: NormStats,
        tokenizer,
        cfg: InferenceConfig | None = None,
        *,
        compiler_options: dict | None = None,
    ):
        """compiler_options go to every jax.jit (tests pass a low XLA optimization level to compile fast on CPU)."""
        self.model, self.params, self.stats, self.tokenizer = model, params, norm_stats, tokenizer
        self.cfg = cfg or InferenceConfig()
        mc = model.config
        self.horizon, self.action_dim, self.image_size = mc.action_horizon, mc.action_dim, mc.image_size
        for key in ("state", "actions"):
            if key not in norm_stats:
                raise KeyError(f"norm stats lack {key!r}")
            if norm_stats[key].dim != self.cfg.state_dim:
                raise ValueError(f"norm stats {key!r} width {norm_stats[key].dim} != state_dim {self.cfg.state_dim}")
        # the robot's state layout travels in the norm stats' meta (checkpoints carry them); older stats: the guess
        self.layout = robot_layout.resolve_layout(self.cfg.state_dim, stats=norm_stats, where="the checkpoint")
        if getattr(tokenizer, "max_len", mc.max_token_len) != mc.max_token_len:
            raise ValueError(f"tokenizer max_len {tokenizer.max_len} != model max_token_len {mc.max_token_len}")
        self.route = self.cfg.route  # the registry name
        rd = self.route_def = get_route(self.route)
        rd.check_model(model)
        if rd.latent:  # the AMC force route reads the windows its ForceConfig was trained on
            fc = model.force_config
            self.slow_samples, self.fast_samples, self.channels = fc.slow_samples, fc.fast_samples, fc.channels
        else:
            c = self.cfg
            self.slow_samples, self.fast_samples, self.channels = c.slow_samples, c.fast_samples, c.wrench_channels
        if self.cfg.use_force and rd.uses_force and self.cfg.normalize_wrench and "wrench" not in norm_stats:
            raise KeyError("use_force with normalize_wrench needs 'wrench' norm stats")
        n = self.cfg.num_steps
        images = self.cfg.images
        jit = functools.partial(jax.jit, compiler_options=compiler_options)
        self.jit = jit  # for protocols that jit their own pure functions of (params, ...) with the same options
        # encode_fn(params, obs, wrench=None, null_obs=None) -> (prefix, z_M or None); sample_fn(params, prefix, z,
        # noise, rtc_prefix, offset) -> actions. The wrench is read by force-token routes, null_obs by RSS guidance.
        if self.cfg.guidance is None:
            encode = jit(lambda p, o, w: rd.encode(model, p, o, images, w))
            self.encode_fn = lambda p, o, wrench=None, null_obs=None: encode(p, o, wrench)
            self.sample_fn = jit(lambda p, pre, z, x0, rp, off: rd.sample(model, p, pre, z, x0, rp, off, n))
        else:
            g = float(self.cfg.guidance)
            encode = jit(lambda p, o, w, u: _encode_guided(rd, model, images, p, o, w, u))
            self.encode_fn = lambda p, o, wrench=None, null_obs=None: encode(p, o, wrench, null_obs)
            self.sample_fn = jit(lambda p, pre, z, x0, rp, off: rd.guided_sample(model, p, pre, z, x0, rp, off, n, g))
        self.force_fn = jit(lambda p, z, s, f, v, off: _force(model, p, z, s, f, v, off)) if rd.latent else None
        self.refuse_fn = jit(lambda p, pre, w: _refuse(model, p, pre, w)) if rd.force_token else None

    # ---- the opt-in fast path (issue 29; amc_jax.eval.fast): one compiled call per chunk / per RTC update
    def fast(self, **options):
        """A `FastPolicy` on this policy (`nn.fast_infer.FastOptions` fields: layers="loop"|"scan", kv_dtype,
        shared_time), built once per option set; this policy's own path stays the reference."""
        from amc_jax.eval.fast import FastPolicy
        from amc_jax.nn.fast_infer import FastOptions

        cache = self.__dict__.setdefault("_fast", {})
        key = tuple(sorted(options.items()))
        if key not in cache:
            cache[key] = FastPolicy(self, FastOptions(**options))
        return cache[key]

    def fast_runner(self, **options):
        """A `FastRTCRunner` (RTCRunner's start / update on the fast path) over `self.fast(**options)`."""
        from amc_jax.eval.fast import FastRTCRunner

        return FastRTCRunner(self.fast(**options))

    def require_amc(self, what: str) -> None:
        """Raise a clear error when `what` needs z_M / the AMC force route and this policy is a baseline."""
        if not get_route(self.route).latent:
            raise ValueError(
                f"{what} needs the AMC latent z_M and force route; this checkpoint is route {self.route!r}"
            )

    # ---- route-aware prefix, latent and conditioning
    def encode(self, obs_dicts: Sequence[dict], prompts: Sequence[str], force_windows=None):
        """(prefix, z_M or None, raw padded states) of B observations: one VLM pass (RSS: two, prompt and null).

        ForceVLA takes its force token from `force_windows` (raw `WrenchHistory.windows` per row, offset 0: the
        newest slow sample), zeros when it is None or the force route is off."""
        obs, raw = self.observation(obs_dicts, prompts)
        wrench = self.current_wrench(force_windows, len(prompts), 0) if self.route_def.force_token else None
        null_obs = None
        if self.cfg.guidance is not None:
            null_obs, _ = self.observation(obs_dicts, [NULL_PROMPT] * len(prompts))
        prefix, z_m = self.encode_fn(self.params, obs, wrench, null_obs)
        return prefix, z_m, raw

    def current_wrench(self, force_windows, batch: int, offset: int) -> jax.Array:
        """ForceVLA's force input (B, 12): the newest normalized sample, both arms [right, left] x 6 (training's
        `current_wrench(wrench_slow)`): of the slow window at offset 0, of the fast window (frame anchor + offset)
        at an RTC update. Zeros when the force route is off or no windows are given."""
        if not self.cfg.use_force or force_windows is None:
            return jnp.zeros((batch, self.model.force_dim), jnp.float32)
        slow, fast, _ = self.force_inputs(force_windows)
        return current_wrench(slow if offset == 0 else fast)

    # ---- inputs
    def observation(self, obs_dicts: Sequence[dict], prompts: Sequence[str]) -> tuple[Observation, np.ndarray]:
        """Model inputs for B raw observations and prompts; also returns the raw padded states (B, A)."""
        batch, raw = observation_batch(obs_dicts, prompts, stats=self.stats, tokenizer=self.tokenizer,
                                       state_dim=self.cfg.state_dim, action_dim=self.action_dim,
                                       image_size=self.image_size, discrete_state=self.cfg.discrete_state)  # fmt: skip
        return Observation.from_batch(batch), raw

    def force_inputs(self, windows: Sequence[tuple[np.ndarray, ...]]):
        """Normalized (slow, fast, fast_valid) batches from raw `WrenchHistory.windows` tuples (training layout)."""
        arrays = force_arrays(windows, self.stats, normalize_wrench=self.cfg.normalize_wrench,
                              slow_samples=self.slow_samples, fast_samples=self.fast_samples,
                              channels=self.channels)  # fmt: skip
        return tuple(jnp.asarray(x) for x in arrays)

    def noise(self, rng, batch: int = 1) -> jax.Array:
        return jax.random.normal(rng, (batch, self.horizon, self.action_dim), jnp.float32)

    def _check_noise(self, noise, b: int) -> jax.Array:
        noise = jnp.asarray(noise, jnp.float32)
        if noise.ndim == 2:
            noise = jnp.broadcast_to(noise[None], (b, *noise.shape))
        if noise.shape != (b, self.horizon, self.action_dim):
            raise ValueError(f"noise must be ({self.horizon}, {self.action_dim}) or (B, H, A), got {noise.shape}")
        return noise

    # ---- outputs
    def to_robot(self, actions: np.ndarray, raw_state: np.ndarray) -> np.ndarray:
        """Model-space (B, H, A) -> absolute joint targets (B, H, 16) in the state layout."""
        out = output_actions(np.asarray(actions), raw_state, self.stats, self.cfg.action_mode, self.cfg.state_dim,
                             self.layout)  # fmt: skip
        return out[..., : self.cfg.state_dim]

    def infer_batch(
        self, obs_dicts: Sequence[dict], prompts: Sequence[str], *, noise=None, rng=None, force_windows=None,
        z_override=None, return_model_space: bool = False,
    ):  # fmt: skip
        """B observations and prompts -> absolute chunks (B, H, 16) at RTC offset 0 (one VLM pass, one sample).

        noise (H, A) is shared by every row; (B, H, A) per row; None draws it from rng (required then).
        force_windows: raw windows per row (WrenchHistory.windows) when the force route is on; None: zero history.
        z_override: (B, 2, Z) replaces the coordinate (interventions, shuffles).
        """
        b = len(prompts)
        if noise is None:
            if rng is None:
                raise ValueError("infer needs noise or rng")
            noise = self.noise(rng, b)
        noise = self._check_noise(noise, b)
        if z_override is not None:
            self.require_amc("z_override")
        prefix, z_m, raw = self.encode(obs_dicts, prompts, force_windows)
        z = z_m if z_override is None else jnp.asarray(z_override, jnp.float32)
        off = jnp.zeros((b,), jnp.int32)
        if self.route_def.latent and self.cfg.use_force and z_override is None:
            if force_windows is None:
                f = ForceInputs.zeros(self.model.force_config, b, rtc_offset=off)
                slow, fast, valid = f.wrench_slow, f.wrench_fast, f.fast_valid
            else:
                slow, fast, valid = self.force_inputs(force_windows)
            z = self.force_fn(self.params, z_m, slow, fast, valid, off)
        x = self.sample_fn(self.params, prefix, z, noise, jnp.zeros_like(noise), off)
        out = self.to_robot(np.asarray(x), raw)
        return (out, np.asarray(x)) if return_model_space else out

    def infer(self, obs_dict: dict, prompt: str, *, noise=None, rng=None, force_windows=None) -> np.ndarray:
        """One observation -> absolute joint targets (H, 16)."""
        fw = None if force_windows is None else [force_windows]
        return self.infer_batch([obs_dict], [prompt], noise=noise, rng=rng, force_windows=fw)[0]


class RTCRunner:
    """One 50-step horizon at a time: `start` (VLM once, offset 0), then `update(i)` for i in the RTC offsets."""

    def __init__(self, policy: InferencePolicy):
        self.policy = policy
        self.offsets = policy.cfg.rtc_offsets
        self._cycle = None  # per-horizon values, replaced by every start()

    def new_history(self) -> WrenchHistory:
        """The wrench history of a new episode (a remote runner returns one that also streams to its server)."""
        return WrenchHistory()

    @property
    def z_m(self) -> jax.Array:
        self.policy.require_amc("RTCRunner.z_m")
        return self._cycle["z_m"]

    @property
    def committed(self) -> np.ndarray:
        """The current chunk in model space (1, H, A)."""
        return np.asarray(self._cycle["chunk"])

    def _windows(self, offset: int, history: WrenchHistory | None):
        p, c = self.policy, self._cycle
        if history is None:
            raise ValueError("the force route is on: pass the WrenchHistory (or set InferenceConfig.use_force=False)")
        return history.windows(c["anchor"], offset, p.slow_samples, p.fast_samples, p.channels > 6)

    def _z(self, offset: int, history: WrenchHistory | None):
        p, c = self.policy, self._cycle
        if p.route_def.force_token:  # the force enters through the prefix fusion, refreshed with the newest wrench
            if p.cfg.use_force and offset > 0:
                w = p.current_wrench([self._windows(offset, history)], 1, offset)
                c["prefix"] = p.refuse_fn(p.params, c["prefix"], w)
            return None
        if not p.cfg.use_force or not p.route_def.latent:
            return c["z_m"]
        win = self._windows(offset, history)
        slow, fast, valid = p.force_inputs([win])
        # from the fixed nominal z_M of this horizon: the correction never accumulates across updates
        z = p.force_fn(p.params, c["z_m"], slow, fast, valid, jnp.full((1,), offset, jnp.int32))
        c["z_exec"] = z
        return z

    def start(self, obs_dict: dict, prompt: str, history: WrenchHistory | None = None, *, noise=None, rng=None):
        """New horizon anchored at the newest frame of `history` (or frame 0): absolute chunk (H, 16)."""
        p = self.policy
        if noise is None:
            if rng is None:
                raise ValueError("start needs noise or rng")
            noise = p.noise(rng, 1)
        noise = p._check_noise(noise, 1)
        anchor = len(history) - 1 if history is not None else 0
        fw = None
        if p.route_def.force_token and p.cfg.use_force:
            if history is None:
                raise ValueError(
                    "the force route is on: pass the WrenchHistory (or set InferenceConfig.use_force=False)"
                )
            fw = [history.windows(anchor, 0, p.slow_samples, p.fast_samples, p.channels > 6)]
        prefix, z_m, raw = p.encode([obs_dict], [prompt], fw)
        self._cycle = {"prefix": prefix, "z_m": z_m, "noise": noise, "raw": raw, "anchor": anchor, "offset": 0}
        z = self._z(0, history)
        chunk = p.sample_fn(
            p.params, self._cycle["prefix"], z, noise, jnp.zeros_like(noise), jnp.zeros((1,), jnp.int32)
        )
        self._cycle["chunk"] = chunk
        return p.to_robot(np.asarray(chunk), raw)[0]

    def update(self, offset: int, history: WrenchHistory | None = None) -> np.ndarray:
        """Regenerate the suffix h >= offset with the newest wrench; h < offset stays the committed chunk exactly."""
        if self._cycle is None:
            raise RuntimeError("RTCRunner.update before start")
        if offset not in self.offsets or offset == 0:
            raise ValueError(f"update offset must be one of {self.offsets[1:]}, got {offset}")
        if offset <= self._cycle["offset"]:
            raise ValueError(f"offsets must increase within a horizon: {self._cycle['offset']} -> {offset}")
        p, c = self.policy, self._cycle
        z = self._z(offset, history)
        # c["prefix"] is read after _z: ForceVLA's update refreshed its fusion there
        chunk = p.sample_fn(p.params, c["prefix"], z, c["noise"], c["chunk"], jnp.full((1,), offset, jnp.int32))
        c["chunk"], c["offset"] = chunk, offset
        return p.to_robot(np.asarray(chunk), c["raw"])[0]
