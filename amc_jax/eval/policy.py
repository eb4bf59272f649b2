"""The inference policy shared by closed-loop evaluation and a deployed robot, and its RTC runner.

`InferencePolicy.infer(obs_dict, prompt)` maps one raw observation (the simulator's / robot's dict: state (16,),
images {camera: uint8 (h, w, 3)}) and a prompt to an absolute joint-target chunk (H, 16) in the state layout:
normalize the state (quantile, no clip), resize the images, tokenize prompt + discretized state, sample the flow
(Euler, t = 1 -> 0), unnormalize and (delta mode) add the anchor state back (`amc_jax.data.output_actions`).

The compute is the runtime's (`amc_jax.runtime`): the policy holds a `JaxBackend` (the route's jitted encode, force
correction / fusion refresh and sampler: `encode_fn`, `force_fn`, `refuse_fn`, `sample_fn` are its), the input
assembly is `runtime.inputs` (numpy, shared with the policy server), and `RTCRunner` is a `runtime.session.Session`
over the policy's backend, the same RTC cycle the server runs: `start` runs the VLM prefix ONCE per 50-step horizon
and samples the whole chunk at offset 0; `update(i)` at i = 10, 20, 30, 40 recomputes z_exec = S(z_M, z_F; pi/4)
from the FIXED nominal z_M with the newest wrench and regenerates only the suffix h >= i, the executed prefix h < i
hard-clamped to the committed chunk (bit-identical), with the same initial noise as the cycle's first sample.

Routes (`InferenceConfig.route`, from the checkpoint's `TrainConfig.route`; the registry `amc_jax.nn.routes` says
what each does, this module compares no route names): "plain" samples the plain pi0.5 backbone (no latent:
z = None), with `guidance` = gamma the RSS two-pass guided sampler over the prompt's and the null prompt's prefixes
(the null prompt tokenized exactly as the training pipeline's prompt dropout: task text "" + the discretized state);
"forcevla" feeds ForceVLA's force token the current wrench (the newest sample of the slow window at a horizon start,
of the fast window at an RTC update, whose fusion is recomputed without another VLM pass), zeros when the force
route is off or no history is given. z_M, the force correction and the latent / force-ablation protocols exist for
the route with a `latent` ("amc") only (`require_amc` names the problem).

Axis legend: B batch, H horizon (50), A action width (32), S state dims (16), Z latent width, W 120 Hz samples,
C force channels (6 or 6 + S), arm axis 2 = [right, left].
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from amc_jax.conventions import CAMERA_ALIASES
from amc_jax.data import robot_layout
from amc_jax.data.norm import NormStats
from amc_jax.data.transforms import NULL_PROMPT
from amc_jax.data.transforms import output_actions
from amc_jax.nn.forcevla import current_wrench
from amc_jax.nn.pi05 import Observation
from amc_jax.nn.pi05 import Pi05
from amc_jax.nn.routes import get_route
from amc_jax.runtime.backend_jax import InferenceConfig
from amc_jax.runtime.backend_jax import JaxBackend
from amc_jax.runtime.history import WrenchHistory
from amc_jax.runtime.inputs import force_arrays
from amc_jax.runtime.inputs import observation_batch
from amc_jax.runtime.inputs import zero_force
from amc_jax.runtime.session import Session

# CAMERA_ALIASES, InferenceConfig, WrenchHistory, force_arrays and observation_batch live in amc_jax.conventions /
# amc_jax.runtime and are re-exported here for the callers that import them from the policy.
__all__ = [
    "CAMERA_ALIASES",
    "InferenceConfig",
    "InferencePolicy",
    "RTCRunner",
    "WrenchHistory",
    "force_arrays",
    "observation_batch",
]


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
        be = self.backend = JaxBackend(model, params, self.cfg, compiler_options=compiler_options)
        self.route, self.route_def = be.route, be.route_def  # the registry name and what the route supports
        self.slow_samples, self.fast_samples, self.channels = be.slow_samples, be.fast_samples, be.channels
        if self.uses_force and self.cfg.normalize_wrench and "wrench" not in norm_stats:
            raise KeyError("use_force with normalize_wrench needs 'wrench' norm stats")
        # the backend's jitted pure functions of (params, ...): encode_fn(params, obs, force=None, null_obs=None) ->
        # (prefix, z_M or None); sample_fn(params, prefix, z, noise, rtc_prefix, offset) -> actions; force_fn /
        # refuse_fn (None where the route has no such step). `jit` for protocols that jit their own functions.
        self.jit, self.encode_fn, self.sample_fn = be.jit, be.encode_fn, be.sample_fn
        self.force_fn, self.refuse_fn = be.force_fn, be.refuse_fn

    @property
    def uses_force(self) -> bool:
        """The wrench reaches the actions: the route has a force input and `cfg.use_force` keeps it on."""
        return bool(self.cfg.use_force and self.route_def.uses_force)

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
        if not get_route(self.route).latent:  # by name: protocol stubs carry only `route`
            raise ValueError(
                f"{what} needs the AMC latent z_M and force route; this checkpoint is route {self.route!r}"
            )

    # ---- route-aware prefix, latent and conditioning
    def force(self, force_windows, batch: int) -> tuple | None:
        """The normalized force input of offset 0 (device arrays): of `force_windows` (raw `WrenchHistory.windows`
        per row), the zero history when None; None when the wrench does not reach the actions."""
        if not self.uses_force:
            return None
        if force_windows is None:
            z = zero_force(batch, 0, slow_samples=self.slow_samples, fast_samples=self.fast_samples,
                           channels=self.channels)  # fmt: skip
            return tuple(jnp.asarray(x) for x in z)
        return self.force_inputs(force_windows)

    def _encode(self, obs_dicts: Sequence[dict], prompts: Sequence[str], force: tuple | None):
        obs, raw = self.observation(obs_dicts, prompts)
        null_obs = None
        if self.cfg.guidance is not None:
            null_obs, _ = self.observation(obs_dicts, [NULL_PROMPT] * len(prompts))
        prefix, z_m = self.encode_fn(self.params, obs, force, null_obs)
        return prefix, z_m, raw

    def encode(self, obs_dicts: Sequence[dict], prompts: Sequence[str], force_windows=None):
        """(prefix, z_M or None, raw padded states) of B observations: one VLM pass (RSS: two, prompt and null).

        ForceVLA takes its force token from `force_windows` (raw `WrenchHistory.windows` per row, offset 0: the
        newest slow sample), zeros when it is None or the force route is off."""
        return self._encode(obs_dicts, prompts, self.force(force_windows, len(prompts)))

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
        force = self.force(force_windows, b)
        prefix, z_m, raw = self._encode(obs_dicts, prompts, force)
        if z_override is None:  # the route's conditioning at offset 0 (AMC: z_exec(0) from z_M and the slow window)
            prefix, z = self.route_def.condition(self.backend, prefix, z_m, force, 0)
        else:
            z = jnp.asarray(z_override, jnp.float32)
        off = jnp.zeros((b,), jnp.int32)
        x = self.sample_fn(self.params, prefix, z, noise, jnp.zeros_like(noise), off)
        out = self.to_robot(np.asarray(x), raw)
        return (out, np.asarray(x)) if return_model_space else out

    def infer(self, obs_dict: dict, prompt: str, *, noise=None, rng=None, force_windows=None) -> np.ndarray:
        """One observation -> absolute joint targets (H, 16)."""
        fw = None if force_windows is None else [force_windows]
        return self.infer_batch([obs_dict], [prompt], noise=noise, rng=rng, force_windows=fw)[0]


class RTCRunner(Session):
    """The runtime's RTC session over an `InferencePolicy`'s JAX backend, with the closed loop's interface
    (`amc_jax.eval.closed_loop.EpisodeRunner`): `start` (VLM once, offset 0), then `update(i)` for i in the RTC
    offsets, on the caller's `WrenchHistory` (a horizon is anchored at its newest frame)."""

    def __init__(self, policy: InferencePolicy):
        be = policy.backend
        super().__init__(be.session_spec(), be, policy.stats, policy.tokenizer, layout=policy.layout)
        self.policy = policy

    def new_history(self) -> WrenchHistory:
        """The wrench history of a new episode (a remote runner returns one that also streams to its server)."""
        return WrenchHistory()

    @property
    def z_m(self) -> jax.Array:
        self.policy.require_amc("RTCRunner.z_m")
        return self._cycle["z_m"]

    def _need_history(self, history: WrenchHistory | None) -> None:
        # in process the history is the caller's: a missing one is a mistake, not the zero history a server assumes
        if history is None and self.spec.use_force:
            raise ValueError("the force route is on: pass the WrenchHistory (or set InferenceConfig.use_force=False)")

    def start(self, obs_dict: dict, prompt: str, history: WrenchHistory | None = None, *, noise=None, rng=None):
        """New horizon anchored at the newest frame of `history`: absolute chunk (H, 16)."""
        p = self.policy
        if noise is None:
            if rng is None:
                raise ValueError("start needs noise or rng")
            noise = p.noise(rng, 1)
        noise = np.asarray(p._check_noise(noise, 1))
        self._need_history(history)
        anchor = len(history) - 1 if history is not None else None
        return self.chunk(obs_dict, prompt, noise, history, anchor)[0]

    def update(self, offset: int, history: WrenchHistory | None = None) -> np.ndarray:
        """Regenerate the suffix h >= offset with the newest wrench; h < offset stays the committed chunk exactly."""
        self.check_update(offset)
        self._need_history(history)
        return self.rtc_update(offset, history)[0]
