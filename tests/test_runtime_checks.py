"""The suite's runtime shape checks are on, and every annotation in amc_jax can be checked.

pyproject.toml runs the tests under jaxtyping's import hook with beartype: every function and dataclass of amc_jax
checks its annotations when called (under jit: while tracing). An annotation the hook cannot evaluate (a name only
imported under TYPE_CHECKING, an alias with unresolvable forward references) silently becomes `Any`, so the second
test lists those.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import pkgutil
import typing

import jax.numpy as jnp
import jaxtyping
import pytest

import amc_jax
from amc_jax.ops import so3
from amc_jax.typing import unchecked


def _hook_active() -> bool:
    return hasattr(so3.so3_exp, "__wrapped__")  # jaxtyped wraps with functools.wraps


def test_hook_checks_shapes_and_unchecked_turns_it_off():
    if not _hook_active():
        pytest.skip("runtime checks are off for this run (--jaxtyping-packages= or JAXTYPING_DISABLE=1)")
    with pytest.raises(jaxtyping.TypeCheckError, match="so3_exp"):
        so3.so3_exp(jnp.zeros((4, 2)))  # annotated Float[..., "... 3"]
    with pytest.raises(jaxtyping.TypeCheckError):
        so3.so3_exp(jnp.zeros((4, 3), jnp.int32))  # not floating
    with unchecked(), pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        so3.so3_exp(jnp.zeros((4, 2)))  # the function's own error
    assert so3.so3_exp(jnp.zeros((2, 3))).shape == (2, 3, 3)  # on again after the block


def _modules():
    for info in pkgutil.walk_packages(amc_jax.__path__, "amc_jax."):
        if not info.name.endswith("__main__"):
            yield importlib.import_module(info.name)


def _functions(mod):
    """(qualified name, function, namespace) for the module's functions, methods and dataclass __init__s."""
    seen = set()

    def walk_class(cls):
        if id(cls) in seen:
            return
        seen.add(id(cls))
        for name, v in vars(cls).items():
            if isinstance(v, staticmethod | classmethod):
                v = v.__func__
            fns = [v.fget, v.fset] if isinstance(v, property) else [v]
            for f in fns:
                f = inspect.unwrap(f) if callable(f) else f
                if inspect.isfunction(f) and f.__module__ == mod.__name__:
                    yield f"{cls.__qualname__}.{name}", f, vars(mod)
            if inspect.isclass(v) and v.__module__ == mod.__name__:
                yield from walk_class(v)
        init = inspect.unwrap(cls.__init__)
        if dataclasses.is_dataclass(cls) and inspect.isfunction(init) and "__init__" in vars(cls):
            yield f"{cls.__qualname__}.__init__", init, init.__globals__  # where the hook resolves its fields

    for name, v in vars(mod).items():
        if inspect.isfunction(v) and v.__module__ == mod.__name__:
            yield name, inspect.unwrap(v), vars(mod)
        elif inspect.isclass(v) and v.__module__ == mod.__name__:
            yield from walk_class(v)


def test_every_annotation_resolves():
    bad = []
    for mod in _modules():
        for qual, fn, ns in _functions(mod):
            for arg, ann in getattr(fn, "__annotations__", {}).items():
                if not isinstance(ann, str):
                    continue

                def probe(value):
                    pass

                probe.__annotations__ = {"value": ann}  # resolved as jaxtyping's hook does, in the namespace
                try:
                    typing.get_type_hints(probe, ns, include_extras=True)
                except Exception as e:  # what jaxtyping's hook would turn into Any
                    bad.append(f"{mod.__name__}.{qual} {arg}: {ann!r} ({type(e).__name__}: {e})")
    assert not bad, "annotations the runtime checks cannot evaluate:\n" + "\n".join(bad)
