"""amc_jax.config: loading `file.py[:arg]`, typed `--set` overrides, errors with suggestions, JSON round trip."""

import argparse
import dataclasses
import json
import os
import textwrap

import pytest

from amc_jax import config as C
from amc_jax.config import ConfigError

CONFIG_SRC = textwrap.dedent(
    """
    from __future__ import annotations

    import dataclasses
    import enum
    import pathlib
    from typing import Literal, Optional

    from amc_jax.config import parse_arg


    class Mode(enum.Enum):
        FAST = "fast"
        SLOW = "slow"


    @dataclasses.dataclass(frozen=True)
    class Optim:
        lr_peak: float = 2.5e-5
        lr_min: float = 2.5e-6
        warmup: int = 1000
        schedule: Literal["cosine", "constant"] = "cosine"

        def __post_init__(self):
            if not 0 < self.lr_min <= self.lr_peak:
                raise ValueError(f"need 0 < lr_min <= lr_peak, got {self.lr_min} > {self.lr_peak}")


    @dataclasses.dataclass(frozen=True)
    class Force:
        cap_deg: float = 45.0
        gru: bool = True


    @dataclasses.dataclass(frozen=True)
    class Config:
        name: str = "base"
        steps: int = 100
        use_images: bool = True
        ratio: float | None = 0.5
        mesh: tuple[int, ...] = (1, -1)
        pair: tuple[int, str] = (1, "a")
        tags: list[str] = dataclasses.field(default_factory=list)
        weights: dict[str, float] = dataclasses.field(default_factory=dict)
        horizon: Literal[10, 50] = 50
        mode: Mode = Mode.FAST
        workdir: pathlib.Path = pathlib.Path("/tmp/x")
        optim: Optim = Optim()
        force: Optional[Force] = None
        arg_seen: Optional[str] = None
        derived: int = dataclasses.field(default=0, init=False)


    def get_config(arg=None):
        a = parse_arg(arg, variant="full", steps=0)
        cfg = Config(arg_seen=arg)
        if a.variant == "tiny":
            cfg = dataclasses.replace(cfg, steps=3, optim=Optim(warmup=1))
        if a.steps:
            cfg = dataclasses.replace(cfg, steps=a.steps)
        return cfg
    """
)


@pytest.fixture
def cfg_file(tmp_path):
    path = tmp_path / "cfgdir" / "mycfg.py"
    path.parent.mkdir()
    path.write_text(CONFIG_SRC)
    return path


@pytest.fixture
def cfg(cfg_file):
    return C.load_config(str(cfg_file))


def test_load_and_arg_parsing(cfg_file):
    base = C.load_config(str(cfg_file))
    assert base.steps == 100 and base.arg_seen is None
    tiny = C.load_config(f"{cfg_file}:tiny")
    assert tiny.steps == 3 and tiny.optim.warmup == 1 and tiny.arg_seen == "tiny"
    assert C.load_config(f"{cfg_file}:variant=tiny,steps=7").steps == 7
    assert C.load_config(f"{cfg_file}:").arg_seen is None  # empty arg is no arg
    assert dataclasses.is_dataclass(tiny) and type(tiny).__dataclass_params__.frozen


def test_overrides_every_type(cfg):
    out = C.apply_overrides(
        cfg,
        [
            "name=hello",
            "steps=1e3",
            "use_images=no",
            "ratio=none",
            "mesh=(2,4)",
            "pair=3,b",
            "tags=[x, 'y z']",
            "weights={'a': 1, 'b': 0.5}",
            "horizon=10",
            "mode=slow",
            "workdir=/tmp/run",
            "optim.lr_peak=1e-4",
            "optim.schedule=constant",
            "force.cap_deg=15",  # None Optional section: created from its defaults
            "steps=42",  # later overrides win
        ],
    )
    assert out.name == "hello" and out.steps == 42 and out.use_images is False and out.ratio is None
    assert out.mesh == (2, 4) and out.pair == (3, "b") and out.tags == ["x", "y z"]
    assert out.weights == {"a": 1.0, "b": 0.5} and out.horizon == 10 and out.mode.name == "SLOW"
    assert str(out.workdir) == "/tmp/run" and out.optim.lr_peak == 1e-4 and out.optim.schedule == "constant"
    assert out.force.cap_deg == 15.0 and out.force.gru is True
    assert type(out.steps) is int and type(out.optim.lr_peak) is float
    # Untouched fields and the original object are unchanged (frozen, replace-based).
    assert out.optim.warmup == cfg.optim.warmup and cfg.name == "base"
    assert C.apply_overrides(out, ["force=none"]).force is None
    assert C.apply_overrides(cfg, ["mesh=()"]).mesh == ()
    assert C.apply_overrides(cfg, ["mesh=8"]).mesh == (8,)
    assert C.apply_overrides(cfg, ["ratio=0.25"]).ratio == 0.25
    for raw, want in [("true", True), ("1", True), ("YES", True), ("off", False), ("0", False)]:
        assert C.apply_overrides(cfg, [f"use_images={raw}"]).use_images is want
    assert C.apply_overrides(cfg, ["name=a=b"]).name == "a=b"  # only the first '=' splits


@pytest.mark.parametrize(
    "override, match",
    [
        ("optim.lr_peek=1", r"unknown config key 'optim.lr_peek'; did you mean 'optim.lr_peak'\?$"),
        ("lr_peek=1", r"did you mean 'optim.lr_peak'\?"),
        ("stpes=1", r"did you mean 'steps'\?"),
        ("zzzzzz=1", r"valid keys at the top level: name, steps"),
        ("optim.qqqqqq=1", r"valid keys in 'optim': lr_peak, lr_min"),
        ("steps=abc", r"bad value 'abc' for config key 'steps': expected int"),
        ("steps=1.5", r"expected int"),
        ("ratio=x", r"expected float \| None"),
        ("use_images=maybe", r"expected bool"),
        ("mesh=1,a", r"expected tuple\[int, \.\.\.\]"),
        ("pair=1,2,3", r"expected tuple\[int, str\]"),
        ("horizon=20", r"expected one of 10, 50"),
        ("optim.schedule=linear", r"expected one of 'cosine', 'constant'"),
        ("mode=medium", r"expected one of 'FAST', 'SLOW'"),
        ("weights=[1]", r"expected dict\[str, float\]"),
        ("optim=3", r"'optim' is a section \(Optim\); set its fields instead: 'optim.lr_peak'"),
        ("optim=none", r"is a section"),
        ("steps.x=1", r"'steps' is not a config section \(its type is int\)"),
        ("optim.lr_peak=1e-9", r"invalid value for config key 'optim.lr_peak': need 0 < lr_min <= lr_peak"),
        ("derived=3", r"derived \(init=False\)"),
        ("steps", r"must look like 'key=value'"),
        ("=3", r"must look like 'key=value'"),
        ("optim..lr_peak=1", r"malformed config key"),
    ],
)
def test_bad_overrides(cfg, override, match):
    with pytest.raises(ConfigError, match=match):
        C.apply_overrides(cfg, [override])


def test_config_error_is_value_error_and_single_string_rejected(cfg):
    assert issubclass(ConfigError, ValueError)
    with pytest.raises(ConfigError, match="sequence"):
        C.apply_overrides(cfg, "steps=3")


def test_parse_arg():
    a = C.parse_arg(None, variant="full", steps=10, lr=0.1, flag=False, mesh=(1, 2), extra=None)
    assert (a.variant, a.steps, a.lr, a.flag, a.mesh, a.extra) == ("full", 10, 0.1, False, (1, 2), None)
    a = C.parse_arg("tiny", variant="full", steps=10)
    assert a.variant == "tiny" and a.steps == 10
    a = C.parse_arg(
        "variant=tiny,steps=5,lr=1e-3,flag,mesh=(3,4),extra=[1]",
        variant="full",
        steps=10,
        lr=0.1,
        flag=False,
        mesh=(1, 2),
        extra=None,
    )
    assert (a.variant, a.steps, a.lr, a.flag, a.mesh, a.extra) == ("tiny", 5, 1e-3, True, (3, 4), [1])
    assert C.parse_arg("flag", flag=False, steps=1).flag is True  # a bare bool name is a flag
    with pytest.raises(
        ConfigError, match=r"unknown config argument 'stepz'; did you mean 'steps'\? valid: variant, steps"
    ):
        C.parse_arg("stepz=3", variant="full", steps=10)
    with pytest.raises(ConfigError, match="expected int"):
        C.parse_arg("steps=many", steps=10)
    with pytest.raises(ConfigError, match="needs a value"):
        C.parse_arg("steps", steps=10)
    with pytest.raises(ConfigError, match="unknown config argument 'tiny'"):
        C.parse_arg("steps=3,tiny", variant="full", steps=10)


def test_path_resolution(cfg_file, tmp_path, monkeypatch):
    other = tmp_path / "elsewhere"
    other.mkdir()
    # Relative to the cwd, with or without the .py suffix.
    monkeypatch.chdir(cfg_file.parent)
    assert C.resolve_config_path("mycfg.py") == cfg_file.resolve()
    assert C.resolve_config_path("mycfg") == cfg_file.resolve()
    # Not in the cwd: found through AMC_CONFIG_DIR (a path list).
    monkeypatch.chdir(other)
    monkeypatch.delenv(C.CONFIG_DIR_ENV, raising=False)
    with pytest.raises(ConfigError, match="config file 'mycfg.py' not found"):
        C.resolve_config_path("mycfg.py")
    monkeypatch.setenv(C.CONFIG_DIR_ENV, os.pathsep.join([str(other), str(cfg_file.parent)]))
    assert C.load_config("mycfg.py:tiny").steps == 3
    # A file in the cwd shadows the config dir.
    (other / "mycfg.py").write_text(CONFIG_SRC.replace('name: str = "base"', 'name: str = "local"'))
    assert C.load_config("mycfg.py").name == "local"
    # The repository's configs/ is the last fallback, also for "configs/x.py" from another cwd.
    monkeypatch.delenv(C.CONFIG_DIR_ENV)
    assert C.resolve_config_path("_example.py") == (C.default_config_dir() / "_example.py").resolve()
    assert C.resolve_config_path("configs/_example.py") == (C.default_config_dir() / "_example.py").resolve()
    with pytest.raises(ConfigError, match=r"did you mean '_example.py'\?"):
        C.resolve_config_path("_exampel.py")


def test_example_config_loads():
    cfg = C.load_config("_example.py:tiny", ["optim.lr_peak=1e-4", "mesh_shape=1,8"])
    assert cfg.steps == 10 and cfg.optim.lr_peak == 1e-4 and cfg.mesh_shape == (1, 8)
    assert C.load_config("_example.py:steps=5").steps == 5


def test_bad_config_files(tmp_path):
    (tmp_path / "noget.py").write_text("X = 1\n")
    with pytest.raises(ConfigError, match="no get_config"):
        C.load_config(str(tmp_path / "noget.py"))
    (tmp_path / "notfrozen.py").write_text(
        "import dataclasses\n@dataclasses.dataclass\nclass A:\n    x: int = 1\ndef get_config(arg):\n    return A()\n"
    )
    with pytest.raises(ConfigError, match="must be frozen"):
        C.load_config(str(tmp_path / "notfrozen.py"))
    (tmp_path / "nested.py").write_text(
        "import dataclasses\n@dataclasses.dataclass\nclass A:\n    x: int = 1\n"
        "@dataclasses.dataclass(frozen=True)\nclass B:\n    a: A = dataclasses.field(default_factory=A)\n"
        "def get_config(arg):\n    return B()\n"
    )
    with pytest.raises(ConfigError, match=r"\ba \(A\) must be frozen"):
        C.load_config(str(tmp_path / "nested.py"))
    (tmp_path / "dict.py").write_text("def get_config(arg):\n    return {'x': 1}\n")
    with pytest.raises(ConfigError, match="must be a frozen dataclass instance, got dict"):
        C.load_config(str(tmp_path / "dict.py"))
    (tmp_path / "noarg.py").write_text(
        "import dataclasses\n@dataclasses.dataclass(frozen=True)\nclass A:\n    x: int = 1\n"
        "def get_config():\n    return A()\n"
    )
    assert C.load_config(str(tmp_path / "noarg.py")).x == 1
    with pytest.raises(ConfigError, match="takes no argument"):
        C.load_config(f"{tmp_path / 'noarg.py'}:tiny")


def test_sibling_import(tmp_path):
    (tmp_path / "_common.py").write_text("STEPS = 77\n")
    (tmp_path / "child.py").write_text(
        "import dataclasses\nimport _common\n@dataclasses.dataclass(frozen=True)\nclass A:\n"
        "    steps: int = _common.STEPS\ndef get_config(arg):\n    return A()\n"
    )
    assert C.load_config(str(tmp_path / "child.py")).steps == 77


def test_argparse_flags(cfg_file):
    parser = C.add_config_flags(argparse.ArgumentParser())
    args = parser.parse_args(["--config", f"{cfg_file}:tiny", "--set", "steps=9", "--set", "optim.warmup=4"])
    cfg = C.config_from_args(args)
    assert cfg.steps == 9 and cfg.optim.warmup == 4
    assert C.config_from_args(parser.parse_args(["--config", str(cfg_file)])).steps == 100
    with pytest.raises(SystemExit):
        parser.parse_args([])
    with pytest.raises(ConfigError, match="unknown config key"):
        C.config_from_args(parser.parse_args(["--config", str(cfg_file), "--set", "nope=1"]))


def test_json_round_trip(cfg, tmp_path):
    cfg = C.apply_overrides(cfg, ["force.cap_deg=15", "tags=a,b", "weights={'w': 2.0}", "mode=SLOW", "ratio=none"])
    path = C.save_config(cfg, tmp_path / "work" / "run1")
    assert path == tmp_path / "work" / "run1" / "config.json"
    data = json.loads(path.read_text())
    assert data == C.config_to_dict(cfg)
    assert data["mesh"] == [1, -1] and data["pair"] == [1, "a"] and data["mode"] == "SLOW" and data["ratio"] is None
    assert data["optim"]["lr_peak"] == 2.5e-5 and data["force"] == {"cap_deg": 15.0, "gru": True}
    assert "derived" in data
    assert [p.name for p in path.parent.iterdir()] == ["config.json"]  # no temp file left behind
    back = C.load_saved_config(type(cfg), path.parent)
    assert back == cfg
    # Overwriting is atomic and replaces the content.
    C.save_config(C.apply_overrides(cfg, ["steps=5"]), path.parent)
    assert json.loads(path.read_text())["steps"] == 5
    with pytest.raises(ConfigError, match=r"unknown config key 'optim.lr_peek' for Optim; did you mean 'lr_peak'"):
        C.config_from_dict(type(cfg), {"optim": {"lr_peek": 1.0}})
    with pytest.raises(ConfigError, match="expected int"):
        C.config_from_dict(type(cfg), {"steps": "x"})


def test_flatten_config_keys_are_settable(cfg):
    flat = C.flatten_config(cfg)
    assert flat["optim.lr_peak"] == 2.5e-5 and flat["mesh"] == [1, -1] and flat["force"] is None
    assert "optim" not in flat
    # Every flattened key (except init=False ones) round-trips through --set with its own printed value.
    for key, value in flat.items():
        if key == "derived":
            continue
        text = json.dumps(value) if isinstance(value, list | dict) else ("none" if value is None else str(value))
        assert C.flatten_config(C.apply_overrides(cfg, [f"{key}={text}"]))[key] == value, key


@dataclasses.dataclass(frozen=True)
class _Pair:
    lo: int = 0
    hi: int = 1

    def __post_init__(self):
        if not self.lo < self.hi:
            raise ValueError(f"need lo < hi, got {self.lo}, {self.hi}")


@dataclasses.dataclass(frozen=True)
class _Outer:
    pair: _Pair = _Pair()
    name: str = "x"


def test_cross_field_rules_hold_in_any_override_order():
    """lo=5 alone breaks lo < hi; with hi=9 after it the final config is valid, in either order."""
    for order in (["pair.lo=5", "pair.hi=9"], ["pair.hi=9", "pair.lo=5"]):
        cfg = C.apply_overrides(_Outer(), order)
        assert cfg.pair == _Pair(5, 9) and type(cfg.pair) is _Pair
    with pytest.raises(ConfigError, match=r"invalid value for config key 'pair.hi': need lo < hi, got 5, 3"):
        C.apply_overrides(_Outer(), ["pair.lo=5", "pair.hi=3"])
    with pytest.raises(ConfigError, match=r"config key 'pair.lo'"):
        C.apply_overrides(_Outer(), ["pair.lo=5", "name=y"])  # never repaired: the final check names the key
