"""'/'-joined paths of parameter trees: the one flattener every room uses (weights, stage masks, train state, export).

`flatten({"a": {"b": x}}) == {"a/b": x}` and `unflatten` inverts it into plain nested dicts. `flatten` accepts any
pytree of dicts (FrozenDicts, flax structs and optax states too: a dataclass field or a sequence index becomes one
path component), so a checkpoint's stored metadata and a TrainState of shardings are compared path by path. Leaves
are whatever `jax.tree_util` calls leaves: empty containers (and optax's MaskedNode) contribute no path.

Path names are the dict keys as strings (openpi's parameter names: `PaliGemma/llm/layers/...`); a key containing
the separator would make the path ambiguous and is refused. Paths come out in `jax.tree_util`'s order (sorted keys).
"""

from __future__ import annotations

from collections.abc import Mapping

import jax

__all__ = ["SEP", "flatten", "path_str", "unflatten"]

SEP = "/"


def _key_str(k) -> str:
    for attr in ("key", "name", "idx"):  # DictKey, GetAttrKey, SequenceKey
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def path_str(key_path, sep: str = SEP) -> str:
    """A `jax.tree_util` key path as one "a/b/c" string; raises if a component contains `sep`."""
    parts = [_key_str(k) for k in key_path]
    for p in parts:
        if sep in p:
            raise ValueError(f"parameter key {p!r} contains the path separator {sep!r}")
    return sep.join(parts)


def flatten(tree, sep: str = SEP) -> dict[str, object]:
    """Pytree -> {"a/b/c": leaf}."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    out: dict[str, object] = {}
    for key_path, leaf in flat:
        path = path_str(key_path, sep)
        if path in out:
            raise ValueError(f"flatten: two leaves map to the path {path!r}")
        out[path] = leaf
    return out


def unflatten(flat: Mapping[str, object], sep: str = SEP) -> dict:
    """{"a/b/c": leaf} -> nested plain dicts; refuses a path under a leaf and duplicate paths."""
    out: dict = {}
    for path, v in flat.items():
        parts = path.split(sep)
        node = out
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ValueError(f"unflatten: {path!r} lies under the leaf {p!r}")
            node = nxt
        if parts[-1] in node:
            raise ValueError(f"unflatten: duplicate or conflicting path {path!r}")
        node[parts[-1]] = v
    return out
