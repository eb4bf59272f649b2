"""The codebooks' initial value, kept in the checkpoint assets so that evaluation can say how far training moved them.

A codebook that ends z_T at cosine ~1 with its initialization has not been learned (SPEC section 3), and its mean
pairwise separation (~90 deg for random rows in 512-D) then only reports the random draw. The latent protocol and
the quickstart report the learned separation beside the initial one, and each code's cosine to its initial value;
for that the initial codebook travels with every checkpoint as the asset `codebook_init` (2 x 13 x Z nested lists,
arm axis [right, left]):

  fresh start          the codebook just drawn by the parameter init (before the first update);
  init_from            the previous stage's asset, carried forward (z_M, B1, B2 start from z_T's learned codebook:
                       their "initial" is still z_T's random draw); absent when that checkpoint has none;
  resume               the asset of the checkpoint resumed from.

Axis legend: M atoms (13), Z latent width, arm axis 2 = [right, left].
"""

from __future__ import annotations

import jax
import numpy as np
from jaxtyping import Float

__all__ = ["ASSET_KEY", "carry", "codebook_of", "initial_codebook", "record"]

ASSET_KEY = "codebook_init"


def codebook_of(params) -> np.ndarray | None:
    """The raw codebook parameter (2, M, Z) of an AMC params tree (nested dicts or "/"-joined flat keys), or None
    (no codebook, or one sharded across hosts: too small to be sharded in practice)."""
    if not params:
        return None
    if "amc/codebook" in params:
        x = params["amc/codebook"]
    else:
        amc = params.get("amc") if hasattr(params, "get") else None
        if amc is None or "codebook" not in amc:
            return None
        x = amc["codebook"]
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        if not x.sharding.is_fully_replicated:
            return None
        x = x.addressable_data(0)
    return np.asarray(jax.device_get(x), np.float32)


def record(assets: dict | None, params, init_from=None) -> dict | None:
    """assets with `codebook_init` set from freshly initialized params (left alone when the codebook came from
    `init_from`, or when the assets already carry one)."""
    if assets is None or ASSET_KEY in assets:
        return assets
    if init_from is not None and codebook_of(init_from) is not None:
        return assets  # loaded, not drawn: the previous stage's asset (if any) was carried by the caller
    cb = codebook_of(params)
    return assets if cb is None else {**assets, ASSET_KEY: cb.tolist()}


def carry(assets: dict | None, previous: dict | None) -> dict | None:
    """assets with the `codebook_init` of `previous` (the assets of init_from or of the checkpoint resumed from)."""
    if assets is None or not previous or ASSET_KEY not in previous or ASSET_KEY in assets:
        return assets
    return {**assets, ASSET_KEY: previous[ASSET_KEY]}


def initial_codebook(assets: dict | None) -> Float[np.ndarray, "2 M Z"] | None:
    """The recorded initial codebook, rows normalized onto the unit sphere (as AMC.codebook uses them), or None."""
    if not assets or ASSET_KEY not in assets:
        return None
    raw = np.asarray(assets[ASSET_KEY], np.float64)
    if raw.ndim != 3 or raw.shape[0] != 2:
        raise ValueError(f"checkpoint asset {ASSET_KEY!r} must be (2, atoms, latent), got shape {raw.shape}")
    return raw / np.linalg.norm(raw, axis=-1, keepdims=True)
