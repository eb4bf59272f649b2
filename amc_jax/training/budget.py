"""Parameter budget of the AMC policy per group, per deployed route and per stage, from `jax.eval_shape` (no memory).

Paper Sec. "Training and Model Size": the deployed atomic route adds 34.56M and the force route 12.40M parameters,
46.96M in all (1.40% over the 3.353B pi0.5 backbone); the B1 GRU predictor is training-only. Groups and stages are
those of `amc_jax.training.stages`, which is why the budget lives in `training/` and not beside the networks.

Our paper-variant widths (AMCConfig / ForceConfig defaults) give, line by line:
  atomic route 34.73M (+0.5%): per-block cross-attention 18 x 1.577M = 28.39M (LN 2048, q 1024->2x256 with bias,
    k, v 512->2x256, out 512->1024 zero-init), direction heads 2 x (2048->1024->512) = 5.25M, arm MLP
    512->1024->512 = 1.05M, detail heads 2 x 2048->4, tangent seeds 2x4x512, codebook 2x13x512, queries 4x2048,
    arm-type embedding and LayerNorm.
  force route 12.41M (+0.07%): encoder 8.99M (tokenizer 88->512, lag table 30x512, 2 pre-LN blocks of width 512
    with 8 heads and MLP 3072, final LN, arm projections 2 x 512->512), adapter 3.41M (W_q, LN, 2-head
    cross-attention 512, W_h 512->2048, W_o 2048->512).
"""

from __future__ import annotations

import dataclasses

from amc_jax.nn.amc import AMCConfig
from amc_jax.nn.config import ModelConfig
from amc_jax.nn.config import get_variant
from amc_jax.nn.force import ForceConfig
from amc_jax.nn.policy import model_from_config
from amc_jax.nn.policy import policy_param_shapes
from amc_jax.training import stages

PAPER_TARGETS = {"atomic": 34.56e6, "force": 12.40e6, "total_added": 46.96e6, "backbone": 3.353e9}


@dataclasses.dataclass(frozen=True)
class Budget:
    variant: str
    groups: dict[str, int]
    routes: dict[str, int]  # deployed: backbone, atomic, force
    training_only: int
    stages: dict[str, dict[str, int]]

    @property
    def added(self) -> int:
        return self.routes["atomic"] + self.routes["force"]

    @property
    def added_fraction(self) -> float:
        return self.added / max(self.routes["backbone"], 1)

    @property
    def deployed(self) -> int:
        return sum(self.routes.values())

    def table(self) -> str:
        """Human-readable report (millions), paper targets alongside for the paper variant."""
        m = lambda n: f"{n / 1e6:10.3f}M"  # noqa: E731
        lines = [f"parameter budget, variant {self.variant!r}", "  groups:"]
        lines += [f"    {g:16s}{m(n)}" for g, n in self.groups.items()]
        lines.append("  deployed routes:")
        for r, n in self.routes.items():
            tgt = PAPER_TARGETS.get(r) if self.variant == "paper" else None
            extra = f"   (paper {tgt / 1e6:.2f}M, {100 * (n / tgt - 1):+.2f}%)" if tgt else ""
            lines.append(f"    {r:16s}{m(n)}{extra}")
        lines.append(f"    {'added':16s}{m(self.added)}   ({100 * self.added_fraction:.2f}% over the backbone)")
        lines.append(f"  training only:  {m(self.training_only)}")
        lines.append("  stages (trainable / frozen):")
        lines += [f"    {s:4s}{m(c['trainable'])} / {m(c['frozen'])}" for s, c in self.stages.items()]
        return "\n".join(lines)


def budget_from_shapes(shapes, variant: str = "?") -> Budget:
    """Budget of a params (or ShapeDtypeStruct) tree of the AMC policy."""
    groups = stages.count_by_group(shapes)
    routes = {r: sum(groups[g] for g in gs) for r, gs in stages.DEPLOYED_ROUTES.items()}
    return Budget(
        variant=variant,
        groups=groups,
        routes=routes,
        training_only=sum(groups[g] for g in stages.TRAINING_ONLY),
        stages=stages.count_by_stage(shapes),
    )


def policy_budget(
    model_config: ModelConfig | str = "paper",
    amc_config: AMCConfig | None = None,
    force_config: ForceConfig | None = None,
) -> Budget:
    """Budget of `model_from_config(...)` via `jax.eval_shape` (a few seconds for the paper variant, no memory)."""
    if isinstance(model_config, str):
        model_config = get_variant(model_config)
    model = model_from_config(model_config, amc_config, force_config)
    return budget_from_shapes(policy_param_shapes(model), model_config.variant)


if __name__ == "__main__":
    import sys

    for v in sys.argv[1:] or ["paper", "small", "tiny"]:
        print(policy_budget(v).table())
