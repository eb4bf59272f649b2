"""The atomic motion coordinate route: codebooks, query tokens Q1-Q4, direction / detail heads, z_M, arm tokens.

Paper, Sec. "An Atomic Vocabulary Fixed by Forward Kinematics" (codebooks E^a on S^511) and Sec. "Full-Observation
Motion Latent": Q1/Q3 give d^a = l2norm(Linear(Linear(h_Q1/Q3))) on S^{Z-1}, Q2/Q4 give c^a = tanh(W_c h) in R^4, four
learned seeds per arm are projected into the tangent plane of d^a and orthonormalized into B_perp^a, r^a = 0.5 sum_k
c_k B_k, and z_M^a = S(d^a, r^a; theta_max) (eq. spherical-update; paper pi/4, `AMCConfig.theta_max`). The ordered
pair [z^R, z^L] is turned into two arm tokens (shared arm MLP + arm-type embedding + per-token LayerNorm, as in the
authors' code) that every action-expert block reads through the per-block cross-attention residual of eq.
(latent-conditioning); that residual itself lives in the backbone (`amc_jax.nn.gemma`, params
`PaliGemma/llm/layers/amc_xattn/...`).

Decisions the paper leaves open (documented here, tested in tests/nn/test_amc.py):
  * Query mask: the four query tokens are appended after the prefix; they read every valid prefix token, the prefix
    never reads them, and the two arms are isolated (4x4 block mask). Within an arm pair the default is causal as in
    the authors' code (Q1 sees Q1; Q2 sees Q1, Q2), option "bidirectional" lets Q1 also see Q2.
  * Per-arm heads are stored stacked on a leading arm axis of 2 ([right, left]); index 0 never touches index 1, so
    the arms stay isolated in the parameters as well as in the attention.
  * The direction head is two Linear layers with no nonlinearity between them (paper and authors' code), computed
    in float32 like every head here (a handful of tokens; bf16 norms on the sphere are not worth the saving).
  * Codebook and query-token init: i.i.d. Gaussian at std 0.02 (the authors' scale; SPEC section 3), codebook rows
    normalized on use (nearly orthogonal in 512-D); no opposite-pair prior. Adam moves a parameter by about the
    learning rate per update whatever its scale, so at std 1.0 a z_T run ends with every code at cosine ~1 to its
    draw (the codebook is not learned); at 0.02 the same updates carry the codes far from it.

Axis legend: B batch, S prefix tokens, T query tokens (4), D LLM width, Z latent width (512), M atoms (13),
K detail dimensions / tangent seeds (4), 2 arms [right, left].
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
from jaxtyping import Array
from jaxtyping import Bool
from jaxtyping import Float

from amc_jax import atoms
from amc_jax.conventions import THETA_MAX_DEG
from amc_jax.ops.sphere import safe_normalize
from amc_jax.ops.sphere import spherical_update
from amc_jax.ops.sphere import tangent_basis

# Re-exported so that code holding a codebook never needs a second import to name its rows.
ATOM_NAMES = atoms.ATOM_NAMES
OPPOSITE = atoms.OPPOSITE
ARMS = atoms.ARMS
NUM_QUERIES = 4  # Q1 (right direction), Q2 (right detail), Q3 (left direction), Q4 (left detail)

QueryMaskMode = Literal["causal", "bidirectional"]


@dataclasses.dataclass(frozen=True)
class AMCConfig:
    """Widths and constants of the atomic route (paper values by default; `tiny()` for CPU tests)."""

    num_atoms: int = atoms.NUM_ATOMS
    latent_dim: int = 512  # Z: codebook rows, d, z_M, arm tokens
    detail_dim: int = 4  # K: tangent coefficients c and learned seeds per arm
    detail_scale: float = 0.5  # r = detail_scale * sum_k c_k B_k
    # Hard cap of z_M = S(d, r; theta_max), radians; a run sets it through TrainConfig.model (nn.config.ModelOptions).
    theta_max: float = math.radians(THETA_MAX_DEG)
    direction_hidden: int = 1024  # Linear(D -> 1024) -> Linear(1024 -> Z) per arm
    arm_mlp_hidden: int = 1024  # shared arm MLP Z -> 1024 -> Z
    query_mask: QueryMaskMode = "causal"
    codebook_init_std: float = 0.02
    query_init_std: float = 0.02

    def __post_init__(self):
        if self.num_atoms != atoms.NUM_ATOMS:
            raise ValueError(f"AMCConfig.num_atoms={self.num_atoms} but amc_jax.atoms defines {atoms.NUM_ATOMS}")
        if self.latent_dim < self.detail_dim + 1:
            raise ValueError(f"AMCConfig: latent_dim {self.latent_dim} must exceed detail_dim {self.detail_dim}")
        if not 0.0 < self.theta_max <= math.pi:
            raise ValueError(f"AMCConfig.theta_max must be in (0, pi], got {self.theta_max}")
        if self.codebook_init_std <= 0 or self.query_init_std <= 0:
            raise ValueError(
                f"AMCConfig: init stds must be > 0, got codebook {self.codebook_init_std}, "
                f"queries {self.query_init_std}"
            )
        if self.query_mask not in ("causal", "bidirectional"):
            raise ValueError(f"AMCConfig.query_mask must be 'causal' or 'bidirectional', got {self.query_mask!r}")

    @classmethod
    def paper(cls, **kw) -> AMCConfig:
        return cls(**kw)

    @classmethod
    def small(cls, **kw) -> AMCConfig:
        return cls(**{"direction_hidden": 256, "arm_mlp_hidden": 256, **kw})  # Z = 512 like ModelConfig "small"

    @classmethod
    def tiny(cls, **kw) -> AMCConfig:
        return cls(**{"latent_dim": 32, "direction_hidden": 32, "arm_mlp_hidden": 32, **kw})

    def replace(self, **kw) -> AMCConfig:
        return dataclasses.replace(self, **kw)


def get_amc_variant(name: str, **kw) -> AMCConfig:
    """`paper` | `small` | `tiny`, matching `amc_jax.nn.config.get_variant` (latent widths 512 / 512 / 32)."""
    try:
        return {"paper": AMCConfig.paper, "small": AMCConfig.small, "tiny": AMCConfig.tiny}[name](**kw)
    except KeyError:
        raise KeyError(f"unknown AMC variant {name!r}; known: paper, small, tiny") from None


@flax.struct.dataclass
class Coords:
    """The motion coordinate of both arms (arm axis [right, left]).

    d: direction on the sphere; c: tanh detail coefficients; basis: orthonormal tangent basis of d;
    r = detail_scale * sum_k c_k basis_k; z_M = S(d, r; theta_max).
    """

    d: Float[Array, "B 2 Z"]
    c: Float[Array, "B 2 K"]
    basis: Float[Array, "B 2 K Z"]
    r: Float[Array, "B 2 Z"]
    z_M: Float[Array, "B 2 Z"]


def query_attention_mask(prefix_mask: Bool[Array, "B S"], mode: QueryMaskMode = "causal") -> Bool[Array, "B S+4 S+4"]:
    """Joint mask of one expert-0 pass over [prefix; Q1..Q4] (rows = queries of attention, cols = keys).

    Prefix rows equal the plain backbone's prefix mask (bidirectional over valid tokens, big_vision semantics) and
    have no query columns, so the prefix's keys and values are exactly the plain ones. Query rows read every valid
    prefix token plus their own arm's query tokens: causal within the pair (authors' code) or bidirectional.
    """
    if mode not in ("causal", "bidirectional"):
        raise ValueError(f"query mask mode must be 'causal' or 'bidirectional', got {mode!r}")
    prefix_mask = jnp.asarray(prefix_mask, bool)
    b, s = prefix_mask.shape
    pp = prefix_mask[:, None, :] & prefix_mask[:, :, None]
    pq = jnp.zeros((b, s, NUM_QUERIES), bool)
    qp = jnp.broadcast_to(prefix_mask[:, None, :], (b, NUM_QUERIES, s))
    arm = jnp.arange(NUM_QUERIES) // 2
    same_arm = arm[:, None] == arm[None, :]
    if mode == "causal":
        same_arm &= jnp.arange(NUM_QUERIES)[None, :] <= jnp.arange(NUM_QUERIES)[:, None]
    qq = jnp.broadcast_to(same_arm, (b, NUM_QUERIES, NUM_QUERIES))
    top = jnp.concatenate([pp, pq], axis=-1)
    bottom = jnp.concatenate([qp, qq], axis=-1)
    return jnp.concatenate([top, bottom], axis=1)


class ArmDense(nn.Module):
    """A Dense layer per arm, stored stacked: kernel (2, in, out), bias (2, out); x (..., 2, in) -> (..., 2, out)."""

    features: int
    kernel_init: nn.initializers.Initializer = nn.initializers.lecun_normal(in_axis=-2, out_axis=-1, batch_axis=(0,))
    num_arms: int = 2

    @nn.compact
    def __call__(self, x: Float[Array, "... 2 I"]) -> Float[Array, "... 2 O"]:
        if x.shape[-2] != self.num_arms:
            raise ValueError(f"ArmDense expects an arm axis of {self.num_arms} at -2, got shape {x.shape}")
        kernel = self.param("kernel", self.kernel_init, (self.num_arms, x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (self.num_arms, self.features), jnp.float32)
        y = jnp.einsum("...ai,aio->...ao", x.astype(jnp.float32), kernel, precision=jax.lax.Precision.HIGHEST)
        return y + bias


def _normal_init(std: float):
    return lambda key, shape, dtype=jnp.float32: std * jax.random.normal(key, shape, dtype)


class AMC(nn.Module):
    """Codebooks, query tokens and heads of the atomic route (params under `amc/...` in the policy).

    Parameters (paper variant): codebook (2, 13, 512), queries (4, D_llm), dir_fc1 (2, D, 1024), dir_fc2
    (2, 1024, 512), detail (2, D, 4), tangent_seeds (2, 4, 512), arm_mlp_fc1 (512, 1024), arm_mlp_fc2 (1024, 512),
    arm_embed (2, 512), arm_ln (512).
    """

    config: AMCConfig
    llm_width: int
    dtype: str = "bfloat16"  # dtype of the arm tokens handed to the action expert

    def setup(self):
        cfg = self.config
        z, k = cfg.latent_dim, cfg.detail_dim
        self.codebook_raw = self.param("codebook", _normal_init(cfg.codebook_init_std), (2, cfg.num_atoms, z))
        # Small query tokens (the authors' 0.02): every block RMS-normalizes its input, so their scale does not
        # change what they read at init, and the optimizer can move them (module docstring, "init").
        self.queries = self.param("queries", _normal_init(cfg.query_init_std), (NUM_QUERIES, self.llm_width))
        self.dir_fc1 = ArmDense(cfg.direction_hidden)
        self.dir_fc2 = ArmDense(z)
        self.detail = ArmDense(k)
        # Seeds ~ N(0, 1/Z) rows: in general position w.r.t. any d, so the tangent basis is well conditioned.
        self.tangent_seeds = self.param("tangent_seeds", _normal_init(1.0 / math.sqrt(z)), (2, k, z))
        self.arm_mlp_fc1 = nn.Dense(cfg.arm_mlp_hidden, param_dtype=jnp.float32)
        self.arm_mlp_fc2 = nn.Dense(z, param_dtype=jnp.float32)
        self.arm_embed = self.param("arm_embed", _normal_init(0.02), (2, z))
        self.arm_ln = nn.LayerNorm(param_dtype=jnp.float32)

    # -- codebooks -------------------------------------------------------------------------------------------------

    def codebook(self) -> Float[Array, "2 M Z"]:
        """The two arms' codebooks, rows normalized onto the unit sphere ([right, left] x atoms.ATOM_NAMES)."""
        return safe_normalize(self.codebook_raw.astype(jnp.float32))

    # -- query tokens ----------------------------------------------------------------------------------------------

    def query_tokens(self, batch: int, dtype=jnp.float32) -> Float[Array, "B 4 D"]:
        """Q1..Q4 broadcast over the batch, to be appended after the embedded prefix."""
        return jnp.broadcast_to(self.queries.astype(dtype)[None], (batch, NUM_QUERIES, self.llm_width))

    # -- heads -----------------------------------------------------------------------------------------------------

    def coordinates(
        self, query_hidden: Float[Array, "B 4 D"], d_override: Float[Array, "B 2 Z"] | None = None
    ) -> Coords:
        """Heads on the final expert-0 hidden states of Q1..Q4 -> d, c, basis, r, z_M (paper Sec. z_M).

        `d_override` (B, 2, Z) replaces the predicted direction before the tangent update: final stabilization
        feeds the stopped-gradient teacher there, interventions feed a codebook row. It is normalized here.
        """
        cfg = self.config
        if query_hidden.ndim != 3 or query_hidden.shape[1:] != (NUM_QUERIES, self.llm_width):
            raise ValueError(f"query_hidden must be (B, 4, {self.llm_width}), got {query_hidden.shape}")
        h = query_hidden.astype(jnp.float32).reshape(query_hidden.shape[0], 2, 2, self.llm_width)
        h_dir, h_det = h[:, :, 0], h[:, :, 1]  # Q1/Q3 and Q2/Q4, each (B, 2, D)
        d = safe_normalize(self.dir_fc2(self.dir_fc1(h_dir)))
        if d_override is not None:
            if d_override.shape != d.shape:
                raise ValueError(f"d_override must be {d.shape} (B, 2, Z), got {d_override.shape}")
            d = safe_normalize(d_override.astype(jnp.float32))
        c = jnp.tanh(self.detail(h_det))
        basis = tangent_basis(d, self.tangent_seeds.astype(jnp.float32)[None])
        r = cfg.detail_scale * jnp.einsum("bak,bakz->baz", c, basis, precision=jax.lax.Precision.HIGHEST)
        z_m = spherical_update(d, r, cfg.theta_max)
        return Coords(d=d, c=c, basis=basis, r=r, z_M=z_m)

    # -- conditioning of the action expert ------------------------------------------------------------------------

    def arm_tokens(self, z: Float[Array, "B 2 Z"]) -> Float[Array, "B 2 Z"]:
        """[z^R, z^L] -> LN(MLP(z^a) + arm_embed[a]): keys/values of the per-block cross-attention residual."""
        if z.ndim != 3 or z.shape[1:] != (2, self.config.latent_dim):
            raise ValueError(f"z must be (B, 2, {self.config.latent_dim}) ordered [right, left], got {z.shape}")
        x = z.astype(jnp.float32)
        x = self.arm_mlp_fc2(nn.gelu(self.arm_mlp_fc1(x))) + self.arm_embed[None]
        return self.arm_ln(x).astype(self.dtype)

    def __call__(self, query_hidden: Float[Array, "B 4 D"]) -> tuple[Coords, Float[Array, "B 2 Z"]]:
        """Touch every parameter (for init): heads -> z_M -> arm tokens; the codebook is read too."""
        coords = self.coordinates(query_hidden)
        tokens = self.arm_tokens(coords.z_M)
        _ = self.codebook()
        _ = self.query_tokens(query_hidden.shape[0])
        return coords, tokens
