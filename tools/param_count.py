"""Parameter counts of a model variant from `jax.eval_shape` (nothing allocated), per top-level group.

    python tools/param_count.py --variant paper [--amc-xattn] [--json out.json]
    python tools/param_count.py --variant paper --policy    # AMCPolicy budget per group, route and stage

`count_params(shapes_tree, groups)` is reusable: groups map a name to a regex over "/"-joined parameter paths
(`re.search`); a leaf counts in every group it matches, and an "other" row collects unmatched leaves.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from amc_jax.paths import flatten  # noqa: E402

BACKBONE_GROUPS = {
    "siglip (img, incl. head)": r"^PaliGemma/img/",
    "llm embedder": r"^PaliGemma/llm/embedder/",
    "gemma expert 0 (paligemma)": (
        r"^PaliGemma/llm/(layers/(attn/(q|kv|attn_vec)_einsum|mlp|pre_attention_norm|pre_ffw_norm)/|final_norm/)"
    ),
    "gemma expert 1 (action, no adaRMS)": r"^PaliGemma/llm/layers/(attn/(q|kv|attn_vec)_einsum_1|mlp_1)/",
    "adaRMS Dense_0 (expert 1)": (
        r"^PaliGemma/llm/(layers/)?(pre_attention_norm_1|pre_ffw_norm_1|final_norm_1)/Dense_0/"
    ),
    "projections + time MLP": r"^(action_in_proj|action_out_proj|time_mlp_in|time_mlp_out)/",
    "amc cross-attention": r"^PaliGemma/llm/layers/amc_xattn/",
    "amc route": r"^amc/",
    "force route": r"^force/",
}


def count_params(shapes_tree, groups: dict[str, str]) -> dict[str, int]:
    """{group: number of scalars} (+ "other" for unmatched leaves, + "total")."""
    flat = flatten(shapes_tree)
    pats = {name: re.compile(rx) for name, rx in groups.items()}
    counts = dict.fromkeys(groups, 0)
    other = 0
    for path, leaf in flat.items():
        n = int(np.prod(leaf.shape))
        hit = False
        for name, pat in pats.items():
            if pat.search(path):
                counts[name] += n
                hit = True
        other += 0 if hit else n
    counts["other"] = other
    counts["total"] = int(sum(int(np.prod(x.shape)) for x in flat.values()))
    return counts


def markdown(counts: dict[str, int], title: str) -> str:
    total = counts["total"]
    lines = [f"| {title} | params | share |", "|---|---:|---:|"]
    for name, n in counts.items():
        if n == 0 and name not in ("total",):
            continue
        lines.append(f"| {name} | {n / 1e6:,.3f}M | {100 * n / total:.2f}% |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variant", default="paper", choices=["paper", "small", "tiny"])
    ap.add_argument("--amc-xattn", action="store_true", help="build the model with the AMC cross-attention residual")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--policy", action="store_true", help="the full AMCPolicy: also per group / route / stage budget")
    args = ap.parse_args(argv)
    if args.policy:  # amc_jax.training.budget: groups and stages of amc_jax.training.stages, paper targets alongside
        from amc_jax.training.budget import policy_budget

        print(policy_budget(args.variant).table())
        return

    from amc_jax.nn import Pi05
    from amc_jax.nn import get_variant
    from amc_jax.nn import param_shapes

    cfg = get_variant(args.variant, amc_xattn=args.amc_xattn)
    counts = count_params(param_shapes(Pi05(cfg)), BACKBONE_GROUPS)
    print(markdown(counts, f"{args.variant}{' + amc_xattn' if args.amc_xattn else ''}"))
    if args.json:
        args.json.write_text(
            json.dumps({"variant": args.variant, "amc_xattn": args.amc_xattn, "counts": counts}, indent=2)
        )


if __name__ == "__main__":
    from amc_jax import entry

    sys.exit(entry.run(main, prog="tools/param_count.py"))
