"""Config plumbing shared by every entry point: `--config file.py[:arg]`, repeated `--set a.b=value`, JSON dump.

A config file is a Python module with `get_config(arg)` returning a frozen dataclass (nested frozen dataclasses
allowed), in the style of big_vision's `get_config(arg)` files:

    from __future__ import annotations
    import dataclasses
    from amc_jax.config import parse_arg

    @dataclasses.dataclass(frozen=True)
    class OptimConfig:
        lr_peak: float = 2.5e-5
        lr_min: float = 2.5e-6
        warmup_steps: int = 1000

        def __post_init__(self):
            # Validate in __post_init__: it runs on construction AND on every --set override (overrides go through
            # dataclasses.replace), so a bad combination fails at startup with a message naming the fields.
            if not 0 < self.lr_min <= self.lr_peak:
                raise ValueError(f"need 0 < lr_min <= lr_peak, got lr_min={self.lr_min}, lr_peak={self.lr_peak}")

    @dataclasses.dataclass(frozen=True)
    class Config:
        optim: OptimConfig = OptimConfig()   # frozen dataclasses are hashable, so plain defaults are fine
        steps: int = 25_000

    def get_config(arg: str | None = None) -> Config:
        a = parse_arg(arg, variant="full", steps=25_000)      # "tiny" or "variant=tiny,steps=10"
        return Config(steps=a.steps if a.variant == "full" else 10)

Where the dataclass types live: define them in an importable module (e.g. under amc_jax/training/) and let the
config files only build instances. A class defined inside a configs/*.py file belongs to a private module that this
loader creates, so its instances cannot be unpickled in a *spawned* process (grain's mp_prefetch uses spawn).

Derived values belong in properties (or, if they must be fields, `object.__setattr__(self, name, value)` inside
`__post_init__`, the documented way to set fields of a frozen dataclass).

Removing a field: list it in the class attribute `RETIRED_FIELDS = {"name": Retired(reason, same_as=value)}` (no
annotation, so it is not a field). A saved config that still carries it loads: the value is dropped, silently when
it equals `same_as` (it behaved as the code does now), with a warning naming the key and the reason otherwise; a
`--set` of it is a ConfigError giving the reason (e.g. where the setting lives now).

Command line: `python -m amc_jax.train --config zm.py:tiny --set optim.lr_peak=1e-4 --set mesh_shape=1,8`.
The file is looked up in the working directory, then in each directory of $AMC_CONFIG_DIR (os.pathsep-separated),
then in the repository's `configs/`. Values are parsed from the dataclass annotations (resolved with
typing.get_type_hints, so configs may use `from __future__ import annotations`): int, float, bool
(true/false/1/0/yes/no/on/off), str, pathlib.Path, enums, Optional[X] ("none"/"null"), Literal[...] (validated),
tuple[X, ...], tuple[X, Y], list[X] ("(1,2)", "[1,2]" or "1,2"), dict (a Python literal). A nested dataclass field
is a section: it can only be set field by field (or to none if it is Optional). Unknown keys and bad values raise
ConfigError (a ValueError) naming the key, the expected type and the nearest valid keys.
"""

from __future__ import annotations

import argparse
import ast
import copy
import dataclasses
import difflib
import enum
import functools
import hashlib
import importlib.util
import inspect
import json
import os
import pathlib
import sys
import tempfile
import types
import typing
import warnings
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any

__all__ = [
    "ConfigError",
    "FieldError",
    "Retired",
    "add_config_flags",
    "apply_overrides",
    "config_from_args",
    "config_from_dict",
    "config_to_dict",
    "default_config_dir",
    "flatten_config",
    "load_config",
    "load_saved_config",
    "parse_arg",
    "resolve_config_path",
    "save_config",
]

CONFIG_DIR_ENV = "AMC_CONFIG_DIR"
CONFIG_FILENAME = "config.json"
_TRUE = ("true", "1", "yes", "on", "y", "t")
_FALSE = ("false", "0", "no", "off", "n", "f")
_NONE = ("none", "null")


class ConfigError(ValueError):
    """A config file, key or value is wrong; the message names what and, where possible, the valid choices."""


_ANY_VALUE = object()


@dataclasses.dataclass(frozen=True)
class Retired:
    """A removed config field (see the module docstring): why it went, and the stored value that needs no warning."""

    reason: str
    same_as: Any = _ANY_VALUE  # the value that behaves like today's code; left out: every stored value warns


def _retired(cls: type) -> Mapping[str, Retired]:
    return getattr(cls, "RETIRED_FIELDS", None) or {}


def _drop_retired(cls: type, name: str, value: Any, key: str) -> None:
    """Warn (unless `value` is the retired field's `same_as`) that a saved config's retired key is ignored."""
    r = _retired(cls)[name]
    if r.same_as is not _ANY_VALUE and json.dumps(_jsonable(value)) == json.dumps(_jsonable(r.same_as)):
        return
    warnings.warn(f"config key '{key}' = {value!r} is no longer a setting and is ignored: {r.reason}", stacklevel=3)


class FieldError(ValueError):
    """A field's value breaks a rule; `key` is its dotted path relative to the dataclass whose check raised it.

    Raise it from `__post_init__` (or a rule table) so that `--set` errors name the field that is wrong, not the
    override that happened to trigger the check (`--set warmup_steps=9999 --set seed=1` blames warmup_steps). A rule
    spanning fields names the others in `related`; the error then names whichever of them the user overrode."""

    def __init__(self, key: str, message: str, related: tuple[str, ...] = ()):
        super().__init__(message)
        self.key, self.related = key, tuple(related)

    def under(self, prefix: str) -> FieldError:
        def up(k):
            return f"{prefix}.{k}" if prefix else k

        return FieldError(up(self.key), str(self), tuple(up(k) for k in self.related))


def _blame(e: BaseException, prefix: str, overridden: Sequence[str]) -> str:
    """The key an override error names: of the fields a FieldError involves, the last one overridden (else its
    primary key); for any other error, the last override whose section failed."""
    if not isinstance(e, FieldError):
        return overridden[-1]
    e = e.under(prefix)
    involved = (e.key, *e.related)
    return next((k for k in reversed(overridden) if k in involved), e.key)


# ----------------------------------------------------------------------------------------------- loading files


def default_config_dir() -> pathlib.Path:
    """The repository's `configs/` directory (next to the `amc_jax` package)."""
    return pathlib.Path(__file__).resolve().parent.parent / "configs"


def _search_dirs() -> list[pathlib.Path]:
    dirs = [pathlib.Path(p) for p in os.environ.get(CONFIG_DIR_ENV, "").split(os.pathsep) if p]
    return [*dirs, default_config_dir()]


def resolve_config_path(path: str | os.PathLike) -> pathlib.Path:
    """Find a config file: as given (absolute or relative to the cwd), then in $AMC_CONFIG_DIR, then in configs/.

    A missing `.py` suffix is added. "configs/x.py" also resolves against the repository root.
    """
    raw = pathlib.Path(path)
    if not str(path):
        raise ConfigError("empty config path; expected --config FILE.py[:ARG]")
    variants = [raw] if raw.suffix == ".py" else [raw.with_name(raw.name + ".py"), raw]
    candidates: list[pathlib.Path] = []
    for v in variants:
        candidates.append(v if v.is_absolute() else pathlib.Path.cwd() / v)
        if not v.is_absolute():
            for d in _search_dirs():
                candidates.append(d / v)
                if v.parts[0] == "configs" and len(v.parts) > 1:
                    candidates.append(d / pathlib.Path(*v.parts[1:]))
    for c in candidates:
        if c.is_file():
            return c.resolve()
    known = sorted({p.name for d in _search_dirs() if d.is_dir() for p in d.glob("*.py")})
    close = difflib.get_close_matches(raw.name if raw.suffix else raw.name + ".py", known, n=3)
    hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    searched = ", ".join(dict.fromkeys(str(c.parent) for c in candidates))
    raise ConfigError(f"config file '{path}' not found (searched {searched}){hint} Known configs: {', '.join(known)}")


def _import_file(path: pathlib.Path) -> types.ModuleType:
    # A stable, private module name: get_type_hints needs the module in sys.modules to resolve string annotations,
    # and pickling/dataclass reprs need a consistent __module__.
    # The path hash keeps two same-named files from different directories apart.
    digest = hashlib.sha1(str(path).encode()).hexdigest()[:8]
    name = "_amc_config_" + "".join(ch if ch.isalnum() else "_" for ch in path.stem) + "_" + digest
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ConfigError(f"cannot import config file {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    # Let a config import helpers that sit next to it (e.g. `import _common`).
    sys.path.insert(0, str(path.parent))
    try:
        spec.loader.exec_module(module)
    except Exception:
        sys.modules.pop(name, None)
        raise
    finally:
        sys.path.remove(str(path.parent))
    return module


def _check_frozen(cfg: Any, where: str) -> None:
    if not (dataclasses.is_dataclass(cfg) and not isinstance(cfg, type)):
        raise ConfigError(f"{where} must be a frozen dataclass instance, got {type(cfg).__name__}")
    if not type(cfg).__dataclass_params__.frozen:
        raise ConfigError(f"{where} ({type(cfg).__name__}) must be frozen: use @dataclasses.dataclass(frozen=True)")
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            _check_frozen(v, f"{where}.{f.name}" if where != "the config" else f.name)


def load_config(spec: str, overrides: Sequence[str] = ()) -> Any:
    """Load `path.py[:arg]`: import the file, call `get_config(arg)` (arg None if absent), apply the overrides."""
    path_str, sep, arg = str(spec).partition(":")
    path = resolve_config_path(path_str)
    module = _import_file(path)
    get_config = getattr(module, "get_config", None)
    if not callable(get_config):
        raise ConfigError(f"config file {path} defines no get_config(arg) function")
    arg_value = arg if sep and arg else None
    n_params = len(inspect.signature(get_config).parameters)
    if n_params == 0:
        if arg_value is not None:
            raise ConfigError(f"{path.name}: get_config() takes no argument, but ':{arg_value}' was given")
        cfg = get_config()
    else:
        cfg = get_config(arg_value)
    _check_frozen(cfg, f"get_config({arg_value!r}) in {path.name}")
    return apply_overrides(cfg, overrides)


# ------------------------------------------------------------------------------------------- type coercion


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is type(None):
        return "None"
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " | ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is not None:
        args = typing.get_args(tp)
        inner = ", ".join("..." if a is Ellipsis else _type_name(a) for a in args)
        return f"{getattr(origin, '__name__', str(origin))}[{inner}]" if args else origin.__name__
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return "one of " + ", ".join(repr(m.name) for m in tp)
    return getattr(tp, "__name__", str(tp))


def _split_top_level(s: str) -> list[str]:
    """Split on commas outside brackets and quotes; a trailing comma gives no empty last item."""
    out, depth, quote, cur = [], 0, None, []
    for ch in s:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    last = "".join(cur).strip()
    if last or out:
        out.append(last)
    if out and out[-1] == "":
        out.pop()
    return out


def _unquote(s: str) -> str:
    s = s.strip()
    if len(s) >= 2 and s[0] == s[-1] and s[0] in "'\"":
        return s[1:-1]
    return s


class _BadValue(Exception):
    pass


def _coerce(raw: Any, tp: Any) -> Any:
    """Convert a command-line string (or an already-typed value) to annotation `tp`; raises _BadValue."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any or tp is object:
        if not isinstance(raw, str):
            return raw
        try:
            return ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            return raw
    if tp is type(None):
        if raw is None or (isinstance(raw, str) and raw.strip().lower() in _NONE):
            return None
        raise _BadValue
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and (raw is None or (isinstance(raw, str) and raw.strip().lower() in _NONE)):
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(raw, a)
            except _BadValue:
                pass
        raise _BadValue
    if origin is typing.Literal:
        for a in args:
            try:
                if _coerce(raw, type(a)) == a:
                    return a
            except _BadValue:
                pass
        raise _BadValue
    if origin in (tuple, list, Sequence) or tp in (tuple, list):
        if isinstance(raw, str):
            s = raw.strip()
            if len(s) >= 2 and ((s[0], s[-1]) in (("(", ")"), ("[", "]"))):
                s = s[1:-1]
            items: list[Any] = _split_top_level(s)
        elif isinstance(raw, list | tuple):
            items = list(raw)
        else:
            raise _BadValue
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(items) != len(args):
                raise _BadValue
            vals = [_coerce(x, a) for x, a in zip(items, args)]
        else:
            elem = args[0] if args else Any
            vals = [_coerce(x, elem) for x in items]
        return list(vals) if origin is list or tp is list else tuple(vals)
    if origin is dict or tp is dict:
        val = raw
        if isinstance(raw, str):
            try:
                val = ast.literal_eval(raw)
            except (ValueError, SyntaxError) as e:
                raise _BadValue from e
        if not isinstance(val, dict):
            raise _BadValue
        if len(args) == 2:
            return {_coerce(k, args[0]): _coerce(v, args[1]) for k, v in val.items()}
        return val
    if tp is bool:
        if isinstance(raw, bool):
            return raw
        if isinstance(raw, str) and raw.strip().lower() in _TRUE:
            return True
        if isinstance(raw, str) and raw.strip().lower() in _FALSE:
            return False
        raise _BadValue
    if tp is int:
        if isinstance(raw, bool):
            raise _BadValue
        if isinstance(raw, int):
            return raw
        try:
            return int(str(raw).strip())
        except ValueError:
            pass
        try:  # "1e3" is a natural way to write a step count
            f = float(str(raw).strip())
        except ValueError as e:
            raise _BadValue from e
        if f.is_integer():
            return int(f)
        raise _BadValue
    if tp is float:
        if isinstance(raw, bool):
            raise _BadValue
        if isinstance(raw, int | float):
            return float(raw)
        try:
            return float(str(raw).strip())
        except ValueError as e:
            raise _BadValue from e
    if tp is str:
        return _unquote(raw) if isinstance(raw, str) else str(raw)
    if isinstance(tp, type) and issubclass(tp, pathlib.PurePath):
        return tp(_unquote(raw) if isinstance(raw, str) else raw)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        if isinstance(raw, tp):
            return raw
        s = _unquote(str(raw))
        for m in tp:
            if s == m.name or s.lower() == m.name.lower() or s == str(m.value):
                return m
        raise _BadValue
    if dataclasses.is_dataclass(tp):
        raise _BadValue
    # An annotation we do not model (e.g. a callable): accept a Python literal, else the raw string.
    if isinstance(raw, str):
        try:
            return ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            return raw
    return raw


@functools.lru_cache(maxsize=256)
def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # an unresolvable annotation: fall back per field below
        return {}


def _field_type(obj: Any, f: dataclasses.Field) -> Any:
    tp = _hints(type(obj)).get(f.name, f.type)
    if isinstance(tp, str):  # unresolved string annotation: the current value's type is the best guess
        cur = getattr(obj, f.name)
        return Any if cur is None else type(cur)
    return tp


def _dataclass_arm(tp: Any) -> type | None:
    """The dataclass type inside `tp` (X or Optional[X]), or None."""
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return tp
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        arms = [a for a in typing.get_args(tp) if dataclasses.is_dataclass(a) and isinstance(a, type)]
        return arms[0] if len(arms) == 1 else None
    return None


# ------------------------------------------------------------------------------------------------ overrides


def _all_keys(obj: Any, prefix: str = "") -> list[str]:
    keys = []
    for f in dataclasses.fields(obj):
        key = prefix + f.name
        keys.append(key)
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            keys.extend(_all_keys(v, key + "."))
    return keys


def _unknown_key(root: Any, key: str, section: str) -> ConfigError:
    keys = _all_keys(root)
    last = key.rsplit(".", 1)[-1]

    def score(k: str) -> float:
        # Best of: the whole dotted key, or only its last component (for a key typed without its section).
        full = difflib.SequenceMatcher(None, key, k).ratio()
        leaf = difflib.SequenceMatcher(None, last, k.rsplit(".", 1)[-1]).ratio()
        return max(full, leaf - 0.05)

    scored = sorted(((score(k), k) for k in keys), reverse=True)
    best = scored[0][0] if scored else 0.0
    # Only the near-ties of the best match: 'optim.lr_peek' suggests lr_peak, not also lr_min.
    close = [k for sc, k in scored if sc >= 0.6 and sc >= best - 0.05][:3]
    msg = f"unknown config key '{key}'"
    if close:
        msg += "; did you mean " + " or ".join(f"'{c}'" for c in close) + "?"
    else:
        where = f"in '{section}'" if section else "at the top level"
        obj = root
        for part in section.split(".") if section else []:
            obj = getattr(obj, part)
        msg += f"; valid keys {where}: " + ", ".join(f.name for f in dataclasses.fields(obj))
    return ConfigError(msg)


def _set(root: Any, obj: Any, parts: list[str], raw: str, key: str, done: str, deferred: list | None = None) -> Any:
    name = parts[0]
    fields = {f.name: f for f in dataclasses.fields(obj)}
    if name not in fields and name in _retired(type(obj)):
        raise ConfigError(f"config key '{key}' was removed: {_retired(type(obj))[name].reason}")
    if name not in fields:
        raise _unknown_key(root, key, done)
    f = fields[name]
    if not f.init:
        raise ConfigError(f"config key '{key}' is derived (init=False) and cannot be set")
    tp = _field_type(obj, f)
    here = f"{done}.{name}" if done else name
    cur = getattr(obj, name)
    if len(parts) == 1:
        dc = _dataclass_arm(tp) or (type(cur) if dataclasses.is_dataclass(cur) else None)
        if dc is not None and not (isinstance(raw, str) and raw.strip().lower() in _NONE and _allows_none(tp)):
            sub = ", ".join(f"'{here}.{g.name}'" for g in dataclasses.fields(dc))
            raise ConfigError(f"config key '{key}' is a section ({dc.__name__}); set its fields instead: {sub}")
        try:
            value = _coerce(raw, tp)
        except _BadValue:
            raise ConfigError(f"bad value {raw!r} for config key '{key}': expected {_type_name(tp)}") from None
    else:
        if not (dataclasses.is_dataclass(cur) and not isinstance(cur, type)):
            dc = _dataclass_arm(tp)
            if cur is None and dc is not None:
                try:
                    cur = dc()  # an Optional section that is None: start from its defaults
                except TypeError as e:
                    raise ConfigError(f"config key '{here}' is None and {dc.__name__} has no defaults: {e}") from e
            else:
                raise ConfigError(
                    f"cannot set '{key}': '{here}' is not a config section (its type is {_type_name(tp)})"
                ) from None
        value = _set(root, cur, parts[1:], raw, key, here, deferred)
    try:
        return dataclasses.replace(obj, **{name: value})
    except ConfigError:
        raise
    except (ValueError, TypeError) as e:  # from the section's __post_init__ validation
        if deferred is None:
            raise ConfigError(f"invalid value for config key '{_blame(e, done, [key])}': {e}") from e
        # A cross-field rule may hold only once a later override lands (`--set num_processes=2 --set process_id=0`):
        # keep the value unvalidated and validate the final config as a whole (apply_overrides).
        deferred.append(key)
        new = copy.copy(obj)
        object.__setattr__(new, name, value)
        return new


def _revalidate(x: Any, prefix: str = "") -> Any:
    """Rebuild a dataclass tree through its constructors, so every __post_init__ check runs on the final values.

    A FieldError leaves with its key made relative to the root (`prefix` is the path of `x`)."""
    if not (dataclasses.is_dataclass(x) and not isinstance(x, type)):
        return x
    kw = {}
    for f in dataclasses.fields(x):
        if f.init:
            kw[f.name] = _revalidate(getattr(x, f.name), f"{prefix}.{f.name}" if prefix else f.name)
    try:
        return type(x)(**kw)
    except FieldError as e:
        raise e.under(prefix) from e


def _allows_none(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in typing.get_args(tp)


def apply_overrides(cfg: Any, overrides: Sequence[str] = ()) -> Any:
    """Apply `["a.b=value", ...]` in order (later ones win) with recursive dataclasses.replace; see module doc.

    Validation that fails part-way (a rule spanning several keys) is re-checked on the final config, so the order of
    related overrides does not matter; the error names the last key whose section failed."""
    if isinstance(overrides, str):
        raise ConfigError("overrides must be a sequence of 'key=value' strings, not a single string")
    if not (dataclasses.is_dataclass(cfg) and not isinstance(cfg, type)):
        raise ConfigError(f"overrides apply to a dataclass config, got {type(cfg).__name__}")
    deferred: list[str] = []  # keys whose section failed validation before the remaining overrides were applied
    for item in overrides:
        key, sep, raw = str(item).partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"override {item!r} must look like 'key=value' (e.g. 'optim.lr_peak=1e-4')")
        parts = key.split(".")
        if any(not p for p in parts):
            raise ConfigError(f"malformed config key '{key}' in override {item!r}")
        cfg = _set(cfg, cfg, parts, raw, key, "", deferred)
    if deferred:
        try:
            cfg = _revalidate(cfg)
        except (ValueError, TypeError) as e:
            # A FieldError names its own key; otherwise the last override whose section failed is the best guess.
            raise ConfigError(f"invalid value for config key '{_blame(e, '', deferred)}': {e}") from e
    return cfg


# ------------------------------------------------------------------------------------- get_config(arg) helper


def parse_arg(arg: str | None, **defaults: Any) -> types.SimpleNamespace:
    """Parse a `get_config(arg)` string: "tiny" or "variant=tiny,steps=10" (big_vision style).

    Every name must be one of `defaults`; values are coerced to the type of the default (bool, int, float, str,
    tuple, None -> a Python literal or the string). A bare word is `name=True` if it names a bool default, else
    the value of the first default ("tiny" -> variant="tiny" when variant is listed first).
    """
    ns = dict(defaults)
    if not arg:
        return types.SimpleNamespace(**ns)
    names = list(defaults)
    for i, tok in enumerate(_split_top_level(arg)):
        if not tok:
            continue
        name, sep, raw = tok.partition("=")
        name = name.strip()
        if not sep:
            if name in defaults:
                if not isinstance(defaults[name], bool):
                    raise ConfigError(f"config argument '{name}' needs a value ({name}=...); it is not a flag")
                name, raw = name, "true"
            elif i == 0 and names:
                name, raw = names[0], tok
            else:
                raise _unknown_arg(name, names)
        if name not in defaults:
            raise _unknown_arg(name, names)
        default = defaults[name]
        if default is None:
            tp: Any = Any
        elif isinstance(default, tuple):
            tp = tuple[type(default[0]), ...] if default else tuple
        else:
            tp = type(default)
        try:
            ns[name] = _coerce(raw, tp)
        except _BadValue:
            raise ConfigError(f"bad value {raw!r} for config argument '{name}': expected {_type_name(tp)}") from None
    return types.SimpleNamespace(**ns)


def _unknown_arg(name: str, names: list[str]) -> ConfigError:
    close = difflib.get_close_matches(name, names, n=3)
    hint = f"did you mean {' or '.join(repr(c) for c in close)}? " if close else ""
    return ConfigError(f"unknown config argument '{name}'; {hint}valid: {', '.join(names) or '(none)'}")


# ---------------------------------------------------------------------------------------------------- argparse


def add_config_flags(parser: argparse.ArgumentParser, required: bool = True) -> argparse.ArgumentParser:
    """Add `--config FILE.py[:ARG]` and repeated `--set KEY=VALUE` to an argparse parser."""
    parser.add_argument(
        "--config",
        required=required,
        metavar="FILE.py[:ARG]",
        help="config file with get_config(arg); looked up in the cwd, $AMC_CONFIG_DIR, then configs/",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="set",
        help="override one config field, e.g. --set optim.lr_peak=1e-4 (repeatable; later wins)",
    )
    return parser


def config_from_args(args: argparse.Namespace) -> Any:
    """The config named by `--config`, with the `--set` overrides applied."""
    if not getattr(args, "config", None):
        raise ConfigError("no config given: pass --config FILE.py[:ARG]")
    return load_config(args.config, getattr(args, "set", None) or [])


# ------------------------------------------------------------------------------------------------- JSON dump


def _jsonable(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _jsonable(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, enum.Enum):
        return v.name
    if isinstance(v, pathlib.PurePath):
        return str(v)
    if v is None or isinstance(v, bool | int | float | str):
        return v
    if hasattr(v, "tolist"):  # numpy scalars / small arrays
        return v.tolist()
    raise ConfigError(f"config value of type {type(v).__name__} is not JSON-serializable: {v!r}")


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """The config as plain JSON types (nested dicts, tuples as lists, enums by name, paths as str)."""
    if not (dataclasses.is_dataclass(cfg) and not isinstance(cfg, type)):
        raise ConfigError(f"expected a dataclass config, got {type(cfg).__name__}")
    return _jsonable(cfg)


def flatten_config(cfg: Any) -> dict[str, Any]:
    """Dotted keys to JSON leaf values ({"optim.lr_peak": 2.5e-5, ...}), e.g. for hparam logging.

    The keys are exactly the ones `--set` accepts for leaf fields; sequences and dicts stay whole values.
    """
    out: dict[str, Any] = {}

    def walk(obj: Any, prefix: str) -> None:
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if dataclasses.is_dataclass(v) and not isinstance(v, type):
                walk(v, f"{prefix}{f.name}.")
            else:
                out[prefix + f.name] = _jsonable(v)

    if not (dataclasses.is_dataclass(cfg) and not isinstance(cfg, type)):
        raise ConfigError(f"expected a dataclass config, got {type(cfg).__name__}")
    walk(cfg, "")
    return out


def save_config(cfg: Any, workdir: str | os.PathLike) -> pathlib.Path:
    """Write the resolved config to `workdir/config.json` atomically (temp file + os.replace); return the path."""
    workdir = pathlib.Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    text = json.dumps(config_to_dict(cfg), indent=2) + "\n"
    path = workdir / CONFIG_FILENAME
    fd, tmp = tempfile.mkstemp(prefix=".config.", suffix=".json.tmp", dir=workdir)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; the dump is meant to be read by anyone
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise
    return path


def config_from_dict(cls: type, data: dict[str, Any], _where: str = "") -> Any:
    """Rebuild a config dataclass of type `cls` from `config_to_dict` output (the inverse of the JSON dump).

    Missing keys keep their defaults; derived (init=False) fields are skipped; retired fields (`RETIRED_FIELDS`)
    are dropped, with a warning unless the stored value is the retired field's `same_as`; unknown keys raise
    ConfigError with suggestions.
    """
    if not (dataclasses.is_dataclass(cls) and isinstance(cls, type)):
        raise ConfigError(f"expected a dataclass type, got {cls!r}")
    if not isinstance(data, dict):
        raise ConfigError(f"config section '{_where or '<root>'}' must be a JSON object, got {type(data).__name__}")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    derived = {f.name for f in dataclasses.fields(cls) if not f.init}
    kwargs = {}
    for name, value in data.items():
        key = f"{_where}.{name}" if _where else name
        if name in derived:  # init=False: recomputed by the class, the dumped value is informational
            continue
        if name not in fields and name in _retired(cls):  # saved before the field was removed
            _drop_retired(cls, name, value, key)
            continue
        if name not in fields:
            close = difflib.get_close_matches(name, list(fields), n=3)
            hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
            raise ConfigError(f"unknown config key '{key}' for {cls.__name__}{hint}")
        tp = hints.get(name, Any)
        dc = _dataclass_arm(tp)
        if dc is not None and isinstance(value, dict):
            kwargs[name] = config_from_dict(dc, value, key)
            continue
        try:
            kwargs[name] = _coerce(value, tp)
        except _BadValue:
            raise ConfigError(f"bad value {value!r} for config key '{key}': expected {_type_name(tp)}") from None
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"invalid config for {cls.__name__}: {e}") from e


def load_saved_config(cls: type, path: str | os.PathLike) -> Any:
    """Read a `config.json` (or a workdir holding one) written by `save_config` back into `cls`."""
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / CONFIG_FILENAME
    with open(path) as fh:
        return config_from_dict(cls, json.load(fh))
