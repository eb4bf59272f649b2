"""The training objectives' view of the network: the `Policy` protocol and `LinenPolicy`, its linen adapter.

The objectives (`amc_jax.training.losses`) reach the network only through `Policy` (encode / codebook / coordinates /
velocity / force_correct / force_predict, plus the bounds theta_max / force_theta_max of the two spherical updates),
so they do not depend on how the backbone is built. `LinenPolicy` adapts a linen module with the
`amc_jax.nn.policy.AMCPolicy` methods (or `PlainPolicy` / `ForceVLA`, which have encode and velocity only).

The bounds are the MODEL's: the free-cone hinges of z_M and B2 read `policy.theta_max` / `policy.force_theta_max`, the
values the module's own spherical updates apply (set once per run through `TrainConfig.model`), so the hinge's cap and
the update's bound cannot drift apart.

Axis legend: B batch, H action horizon, A action dim (32), Z latent width, M atoms (13), W 120 Hz wrench samples,
C wrench channels; the arm axis (size 2) is ordered [right, left].
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any
from typing import Protocol
from typing import runtime_checkable

from jaxtyping import Array
from jaxtyping import Float

from amc_jax.nn.pi05 import Observation
from amc_jax.nn.policy import masked_image_observation
from amc_jax.typing import Params

__all__ = ["VISION_FREE_IMAGES", "LinenPolicy", "Policy"]

VISION_FREE_IMAGES = ("drop", "mask")


@runtime_checkable  # the test suite's runtime checks test `policy: Policy` (method presence only)
class Policy(Protocol):
    """What the objectives need from the network (all functions of explicit params; batch is a training batch).

    An AMC policy also has `theta_max` / `force_theta_max` (radians), the bounds of the model's own updates
    z_M = S(d, r; theta_max) and z_exec = S(z_M, z_F; force_theta_max); the hinges use them as their caps. They are
    not members of the protocol: the plain routes have no bounds (LinenPolicy raises AttributeError naming that),
    and a runtime-checkable protocol's isinstance would read them.
    """

    def encode(self, params: Params, batch: dict, *, vision: bool) -> Any: ...
    def codebook(self, params: Params) -> Float[Array, "2 M Z"]: ...
    def coordinates(self, params: Params, prefix: Any, d_override: Array | None = None) -> Any: ...
    def velocity(self, params: Params, prefix: Any, x_t, time, z, update_mask=None) -> Float[Array, "B H A"]: ...
    def force_correct(self, params: Params, z_m, wrench_slow, wrench_fast, fast_valid, rtc_offset) -> tuple: ...
    def force_predict(self, params: Params, wrench_slow) -> Float[Array, "B 2 W C"]: ...


@dataclasses.dataclass(frozen=True)
class LinenPolicy:
    """Adapts a linen module with the `amc_jax.nn.policy.AMCPolicy` methods to `Policy`.

    `observation_fn` turns a training batch into the module's observation (default `Observation.from_batch`);
    vision is withheld by `encode(obs, images=vision_free_images)` ("drop": image tokens absent, as the authors'
    code; "mask": LA4VLA-style masked slots; camera slots the batch lacks are filled by
    `amc_jax.nn.policy.masked_image_observation`). `codebook_path` is the "/"-joined path of the (2, M, Z)
    dictionaries. `encode_kwargs_fn(batch)` gives extra keyword arguments of the module's encode (ForceVLA: the
    current wrench, its route's `encode_kwargs` in `amc_jax.nn.routes`). The bounds are read from the module
    (`theta_max`, `force_theta_max`: `AMCPolicy` exposes its AMC / force configs' values).
    """

    module: Any
    observation_fn: Callable[[dict], Any] = Observation.from_batch
    codebook_path: str = "amc/codebook"
    vision_free_images: str = "drop"
    encode_kwargs_fn: Callable[[dict], dict] | None = None

    def __post_init__(self):
        if self.vision_free_images not in VISION_FREE_IMAGES:
            raise ValueError(f"vision_free_images must be 'drop' or 'mask', got {self.vision_free_images!r}")

    def _bound(self, name: str) -> float:
        value = getattr(self.module, name, None)
        if value is None:
            raise AttributeError(
                f"{type(self.module).__name__} has no {name}: only a model with the AMC routes (AMCPolicy) bounds a "
                "latent update, so only its objectives have a free-cone hinge"
            )
        return float(value)

    @property
    def theta_max(self) -> float:
        return self._bound("theta_max")

    @property
    def force_theta_max(self) -> float:
        return self._bound("force_theta_max")

    def _apply(self, params, *args, method, **kw):
        return self.module.apply({"params": params}, *args, method=method, **kw)

    def encode(self, params, batch, *, vision):
        obs = self.observation_fn(batch)
        images = "full" if vision else self.vision_free_images
        if images == "mask" and hasattr(obs, "image_masks"):
            obs = masked_image_observation(obs, self.module.config)
        kw = self.encode_kwargs_fn(batch) if self.encode_kwargs_fn is not None else {}
        return self._apply(params, obs, images=images, method="encode", **kw)

    def codebook(self, params):
        node = params
        for key in self.codebook_path.split("/"):
            if not isinstance(node, dict) or key not in node:
                raise KeyError(f"codebook parameter {self.codebook_path!r} not found (missing {key!r})")
            node = node[key]
        return node

    def coordinates(self, params, prefix, d_override=None):
        return self._apply(params, prefix, d_override=d_override, method="coordinates")

    def velocity(self, params, prefix, x_t, time, z, update_mask=None):
        return self._apply(params, prefix, x_t, time, z, update_mask, method="velocity")

    def force_correct(self, params, z_m, wrench_slow, wrench_fast, fast_valid, rtc_offset):
        return self._apply(params, z_m, wrench_slow, wrench_fast, fast_valid, rtc_offset, method="force_correct")

    def force_predict(self, params, wrench_slow):
        return self._apply(params, wrench_slow, method="force_predict")
