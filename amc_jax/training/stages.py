"""Parameter groups, per-stage trainable masks and stage hyper-parameters (SPEC section 3, paper Tab. training).

Every parameter leaf, named by its "/"-joined path, belongs to exactly one group (the regexes are disjoint and
`group_of` raises for a leaf no group claims):

  vlm             PaliGemma/img/... and expert-0 params of PaliGemma/llm (no path component ending in "_1"), and the
                  optional continuous state token's state_proj (it feeds the prefix)
  action_expert   PaliGemma/llm params with a component ending in "_1" (openpi's expert-1 naming), and
                  action_in_proj, action_out_proj, time_mlp_in, time_mlp_out
  atomic          amc/... except the codebook (queries, heads, seeds, arm tokens) and the per-block
                  cross-attention residual PaliGemma/llm/layers/amc_xattn/...
  codebook        amc/codebook
  force_encoder   force/encoder/...
  force_adapter   force/adapter/...
  force_predictor force/predictor/...      (B1 only; not deployed)

Stages (whitelists of trainable groups; everything else is frozen):
  zt  VLA + atomic modules incl. codebooks      vlm, action_expert, atomic, codebook
  zm  VLA + atomic modules, codebooks frozen    vlm, action_expert, atomic
  b1  force encoder + GRU predictor             force_encoder, force_predictor
  b2  action expert + force adapter             action_expert, force_adapter
      (VLM, queries, heads, codebooks, atomic cross-attention and the B1 encoder frozen)

Routes (`TrainConfig.route`; the registry `amc_jax.nn.routes` holds each route's groups, stages and extra trainable
groups) own different groups, so a stage's trainable set is the stage's whitelist restricted to the route's groups
(`route_trainable`), plus what a route adds:
  amc       AMCPolicy: every group; stages zt, zm, b1, b2 as above
  plain     plain pi0.5 backbone (baselines pi0.5, RSS, LA4VLA): vlm, action_expert; stages zt, zm
  forcevla  ForceVLA late fusion: vlm, action_expert, force_adapter; stage zm, its fusion trained with the VLM and
            the action expert (related-work.md section 1.4)
`route_mask` refuses a trainable group that matches no parameter of the model, a model holding groups its route
does not own, and an empty trainable set: a mask never silently trains nothing.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

from amc_jax.nn.routes import get_route
from amc_jax.paths import flatten
from amc_jax.paths import unflatten

_LLM = "PaliGemma/llm/"
# A path component ending in "_1": openpi names every expert-1 module that way (q_einsum_1, mlp_1, final_norm_1).
_EXPERT1 = r"(?:[^/]*/)*[^/]*_1(?:/.*)?"

_PROJ = "(?:action_in_proj|action_out_proj|time_mlp_in|time_mlp_out)"

GROUPS: dict[str, str] = {
    "vlm": rf"PaliGemma/img/.*|{_LLM}(?!layers/amc_xattn/)(?!{_EXPERT1}$).*|state_proj/.*",
    "action_expert": rf"{_LLM}(?!layers/amc_xattn/){_EXPERT1}|{_PROJ}/.*",
    "atomic": rf"amc/(?!codebook$).*|{_LLM}layers/amc_xattn/.*",
    "codebook": r"amc/codebook",
    "force_encoder": r"force/encoder/.*",
    "force_adapter": r"force/adapter/.*",
    "force_predictor": r"force/predictor/.*",
}
_COMPILED = {name: re.compile(rx) for name, rx in GROUPS.items()}

# Groups that ship in the deployed policy, by route (paper Sec. training: 34.56M atomic, 12.40M force).
DEPLOYED_ROUTES: dict[str, tuple[str, ...]] = {
    "backbone": ("vlm", "action_expert"),
    "atomic": ("atomic", "codebook"),
    "force": ("force_encoder", "force_adapter"),
}
TRAINING_ONLY = ("force_predictor",)


@dataclasses.dataclass(frozen=True)
class StageConfig:
    """One training stage: trainable groups and its optimizer schedule (paper values)."""

    name: str
    trainable: tuple[str, ...]
    steps: int
    lr_peak: float
    lr_min: float
    warmup_steps: int
    batch_size: int = 256
    images: str = "full"  # "drop" for the vision-free z_T grounding

    def __post_init__(self):
        unknown = [g for g in self.trainable if g not in GROUPS]
        if unknown:
            raise ValueError(f"stage {self.name!r}: unknown groups {unknown}; known {sorted(GROUPS)}")
        if not 0 < self.lr_min <= self.lr_peak:
            raise ValueError(f"stage {self.name!r}: need 0 < lr_min <= lr_peak, got {self.lr_min}, {self.lr_peak}")
        if not 0 <= self.warmup_steps < self.steps:
            raise ValueError(f"stage {self.name!r}: warmup {self.warmup_steps} must be in [0, steps={self.steps})")

    def replace(self, **kw) -> StageConfig:
        return dataclasses.replace(self, **kw)


STAGES: dict[str, StageConfig] = {
    "zt": StageConfig(
        "zt", ("vlm", "action_expert", "atomic", "codebook"), 25_000, 2.5e-5, 2.5e-6, 1000, images="drop"
    ),
    "zm": StageConfig("zm", ("vlm", "action_expert", "atomic"), 25_000, 2.5e-5, 2.5e-6, 1000),
    "b1": StageConfig("b1", ("force_encoder", "force_predictor"), 5_000, 1e-4, 1e-5, 300),
    "b2": StageConfig("b2", ("action_expert", "force_adapter"), 5_000, 5e-6, 1e-6, 200),
}
ZM_STEPS_FORCE_RECIPE = 20_000  # the force-enabled recipe runs 20k z_M updates before B1 and B2


def get_stage(stage: str | StageConfig) -> StageConfig:
    if isinstance(stage, StageConfig):
        return stage
    try:
        return STAGES[stage]
    except KeyError:
        raise KeyError(f"unknown stage {stage!r}; known: {sorted(STAGES)}") from None


def check_route(route: str, stage: str | StageConfig | None = None) -> None:
    """Raise unless `route` is known (`amc_jax.nn.routes`) and (when given) `stage` is one it trains."""
    r = get_route(route)
    if stage is not None:
        r.check_stage(get_stage(stage).name)


def route_trainable(stage: str | StageConfig, route: str = "amc") -> tuple[str, ...]:
    """The trainable groups of `stage` for the model of `route` (the stage whitelist for route amc, which owns every
    group)."""
    check_route(route, stage)
    r = get_route(route)
    unknown = [g for g in r.groups + r.extra_trainable if g not in GROUPS]
    if unknown:
        raise ValueError(f"route {r.name!r} names unknown parameter groups {unknown}; known {sorted(GROUPS)}")
    want = tuple(get_stage(stage).trainable) + r.extra_trainable
    return tuple(dict.fromkeys(g for g in want if g in r.groups))


def route_mask(params_or_shapes, stage: str | StageConfig, route: str = "amc"):
    """`trainable_mask` for the model of `route`, with checks that the mask trains what it says.

    Raises if the trainable set is empty, if a trainable group matches no leaf, or if the tree holds a group the
    route does not own (e.g. `amc/...` leaves in a route-plain model). For route amc on the AMCPolicy the mask equals
    `trainable_mask(params_or_shapes, stage)`.
    """
    groups = route_trainable(stage, route)
    r = get_route(route)
    route = r.name
    st = get_stage(stage)
    if not groups:
        raise ValueError(f"route {route!r}, stage {st.name!r}: no trainable group (stage trains {st.trainable})")
    counts = count_by_group(params_or_shapes)
    foreign = [g for g, n in counts.items() if n and g not in r.groups]
    if foreign:
        raise ValueError(f"route {route!r}: the model has parameters of groups {foreign}, which the route does not own")
    empty = [g for g in groups if counts[g] == 0]
    if empty:
        raise ValueError(
            f"route {route!r}, stage {st.name!r}: trainable groups {empty} match no parameter of the model "
            f"(groups present: {[g for g, n in counts.items() if n]})"
        )
    return unflatten({k: group_of(k) in groups for k in _flat(params_or_shapes)})


def group_of(path: str) -> str:
    """The one group whose regex fullmatches `path`; raises if none or several do."""
    hits = [name for name, rx in _COMPILED.items() if rx.fullmatch(path)]
    if len(hits) != 1:
        raise ValueError(f"parameter {path!r} matches {len(hits)} groups {hits}; every leaf needs exactly one")
    return hits[0]


def _flat(tree) -> dict[str, object]:
    if "params" in tree and len(tree) == 1:
        raise ValueError("pass the params tree itself, not {'params': ...}")
    return flatten(tree)


def trainable_mask(params_or_shapes, stage: str | StageConfig):
    """Pytree of bool: True for leaves trained in `stage`, False for frozen ones (arrays or ShapeDtypeStructs)."""
    st = get_stage(stage)
    return unflatten({k: group_of(k) in st.trainable for k in _flat(params_or_shapes)})


def count_by_group(params_or_shapes) -> dict[str, int]:
    """Number of scalars per group (every group present, 0 where absent)."""
    out = dict.fromkeys(GROUPS, 0)
    for path, leaf in _flat(params_or_shapes).items():
        out[group_of(path)] += int(np.prod(leaf.shape))
    return out


def count_by_stage(params_or_shapes) -> dict[str, dict[str, int]]:
    """Per stage: trainable and frozen scalar counts."""
    groups = count_by_group(params_or_shapes)
    total = sum(groups.values())
    res = {}
    for name, st in STAGES.items():
        n = sum(groups[g] for g in st.trainable)
        res[name] = {"trainable": n, "frozen": total - n}
    return res


def leaves_by_group(params_or_shapes) -> dict[str, list[str]]:
    """Group -> sorted leaf paths (for inspection and tests)."""
    out: dict[str, list[str]] = {g: [] for g in GROUPS}
    for path in _flat(params_or_shapes):
        out[group_of(path)].append(path)
    return {g: sorted(v) for g, v in out.items()}
