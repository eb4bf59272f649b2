"""The layer order of WORKSPACE.md "Layout", enforced on the code.

Every import of every module in `amc_jax/`, `amc_torch/`, `configs/`, `tools/` and `experiments/` (top level and
inside functions, read with `ast`, nothing imported) must name its own floor or a floor below it in `LAYERS`. On top
of the order: `amc_jax.lerobot` and `amc_torch` import nothing else from amc_jax (`SELF_CONTAINED`), `amc_torch`
imports no JAX (`NO_JAX`), and an entry point (`ENTRY_POINTS`) is imported by nothing but entry points and scripts,
which take only its run function (a builder or constant an entry point holds belongs on a library floor). Tests may
import anything and are not read.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCANNED = ("amc_jax", "amc_torch", "configs", "tools", "experiments")

# Floors, lowest first: a module may import from its own floor and from every floor before it. A dotted name
# covers the module or package and everything under it; the bare package root `amc_jax` (its __init__ holds only
# the version) covers itself alone, so a new room must be placed here before its imports pass.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    # ground floor: shared facts and helpers with no amc_jax dependencies beyond each other; conventions.py holds
    # the cross-cutting constants beside atoms.py (issue 15, item 4), paths.py the one "/"-path flattener
    (
        "ground",
        (
            "amc_jax",
            "amc_jax.atoms",
            "amc_jax.conventions",
            "amc_jax.typing",
            "amc_jax.paths",
            "amc_jax.config",
            "amc_jax.config_rules",
            "amc_jax.entry",
            "amc_jax._env",
            "amc_jax.lerobot",
        ),
    ),
    ("ops", ("amc_jax.ops",)),
    ("kinematics", ("amc_jax.kinematics",)),
    ("labels", ("amc_jax.labels",)),
    ("sim", ("amc_jax.sim",)),
    ("planner", ("amc_jax.planner",)),
    ("nn", ("amc_jax.nn",)),
    ("weights", ("amc_jax.weights", "amc_jax.tokenizer")),
    ("data", ("amc_jax.data",)),
    # the inference runtime below eval and serve: input assembly, wrench history, the RTC session, the JAX backend
    ("runtime", ("amc_jax.runtime",)),
    ("training", ("amc_jax.training",)),
    # experiment configs build frozen dataclasses from the floors below (data, nn, training configs); never from
    # eval or an entry point, so loading a config cannot pull in a CLI
    ("configs", ("configs",)),
    ("eval", ("amc_jax.eval",)),
    ("export", ("amc_jax.export",)),
    # entry points: `python -m amc_jax.train`, `python -m amc_jax.quickstart`
    ("entry", ("amc_jax.train", "amc_jax.quickstart")),
    # the PyTorch port: above the library so that no amc_jax module imports torch code (see also SELF_CONTAINED)
    ("amc_torch", ("amc_torch",)),
    # the policy server: above amc_torch (its torch backend loads the port) and eval (it loads the policy)
    ("serve", ("amc_jax.serve",)),
    # CLIs, benchmarks and per-table experiment scripts: may import everything above
    ("scripts", ("tools", "experiments")),
)

# Packages that import nothing from amc_jax outside themselves.
SELF_CONTAINED = {
    "amc_jax.lerobot": "the LeRobot v3.0 format is on the ground floor and imports nothing else from amc_jax",
    "amc_torch": "the PyTorch port runs without amc_jax installed",
}
JAX_PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax", "chex")
NO_JAX = {"amc_torch": "the PyTorch port imports no JAX"}

# Entry point -> the names other entry points and scripts may import from it (running it, never its innards).
ENTRY_POINTS = {"amc_jax.train": ("train", "main"), "amc_jax.quickstart": ("main",)}

# (importer, imported module) pairs that break a rule today and are being removed on another branch. Each entry
# must still break a rule (test_known_breaks_still_exist), so the list empties as the fixes land.
KNOWN_BREAKS: dict[tuple[str, str], str] = {}


@dataclasses.dataclass(frozen=True)
class Import:
    importer: str  # dotted module name of the importing file
    target: str  # dotted module imported (resolved: `from amc_jax import atoms` -> amc_jax.atoms)
    names: tuple[str, ...] | None  # the names taken by `from target import ...`; None for `import target`
    where: str  # path:line

    def __str__(self) -> str:
        what = f"from {self.target} import {', '.join(self.names)}" if self.names else f"import {self.target}"
        return f"{self.where}: {self.importer}: `{what}`"


# ------------------------------------------------------------------------------------------------ reading imports
def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _is_module(dotted: str) -> bool:
    p = REPO.joinpath(*dotted.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def read_imports(path: Path, text: str | None = None) -> list[Import]:
    """Every import statement of one file (its `text`, default read from `path`), resolved to dotted module names
    (relative imports included)."""
    tree = ast.parse(path.read_text() if text is None else text, filename=str(path))
    me = module_name(path)
    here = path.parent
    out = []
    rel = path.relative_to(REPO)
    for node in ast.walk(tree):
        if not isinstance(node, ast.Import | ast.ImportFrom):
            continue
        where = f"{rel}:{node.lineno}"
        if isinstance(node, ast.Import):
            for alias in node.names:
                out.append(Import(me, _sibling(alias.name, here), None, where))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                pkg = me.split(".") if _is_package(path) else me.split(".")[:-1]
                base = ".".join(pkg[: len(pkg) - (node.level - 1)] + ([node.module] if node.module else []))
            else:
                base = _sibling(node.module, here)
            names = tuple(a.name for a in node.names)
            plain = [n for n in names if not _is_module(f"{base}.{n}")]
            for n in names:
                if n not in plain:  # `from amc_jax import atoms`: the module amc_jax.atoms
                    out.append(Import(me, f"{base}.{n}", None, where))
            if plain:
                out.append(Import(me, base, tuple(plain), where))
    return out


def _sibling(name: str, here: Path) -> str:
    """A bare import of a file next to a script (configs' `from common import ...`) is that file."""
    if here.joinpath(f"{name.split('.')[0]}.py").is_file() and not (here / "__init__.py").is_file():
        return module_name(here / f"{name.split('.')[0]}.py") + name[len(name.split(".")[0]) :]
    return name


def scanned_files() -> list[Path]:
    files = []
    for top in SCANNED:
        files += sorted(p for p in (REPO / top).rglob("*.py") if "results" not in p.relative_to(REPO).parts)
    return files


# ------------------------------------------------------------------------------------------------ the rules
def _covers(prefix: str, name: str) -> bool:
    return name == prefix or (prefix != "amc_jax" and name.startswith(prefix + "."))


def floor_of(name: str) -> int | None:
    """Index into LAYERS of the floor holding module `name` (longest matching entry), None when not placed."""
    best, best_len = None, -1
    for i, (_, members) in enumerate(LAYERS):
        for m in members:
            if _covers(m, name) and len(m) > best_len:
                best, best_len = i, len(m)
    return best


def _owner(name: str, table) -> str | None:
    return next((k for k in table if _covers(k, name)), None)


def _ours(name: str) -> bool:
    return name.split(".")[0] in SCANNED


def violation(imp: Import) -> str | None:
    """The rule `imp` breaks, in words; None when it is allowed."""
    top = imp.target.split(".")[0]
    if (owner := _owner(imp.importer, NO_JAX)) and top in JAX_PACKAGES:
        return f"{NO_JAX[owner]} ({top} is JAX)"
    if not _ours(imp.target):
        return None
    if (owner := _owner(imp.importer, SELF_CONTAINED)) and not _covers(owner, imp.target):
        return SELF_CONTAINED[owner]
    src, dst = floor_of(imp.importer), floor_of(imp.target)
    if src is None or dst is None:
        missing = imp.importer if src is None else imp.target
        return f"{missing} is on no floor: place it in LAYERS (tests/test_layers.py) and WORKSPACE.md"
    if dst > src:
        return (
            f"floor {LAYERS[src][0]!r} may not import floor {LAYERS[dst][0]!r} "
            "(a module imports its own floor and the floors below it)"
        )
    entry = _owner(imp.target, ENTRY_POINTS)
    if entry and not _covers(entry, imp.importer):
        allowed = ENTRY_POINTS[entry]
        if imp.names is None or set(imp.names) - set(allowed):
            return (
                f"an entry point gives others only its run function ({', '.join(allowed)}); "
                f"what else {entry} holds belongs on a library floor"
            )
    return None


@functools.cache
def all_violations() -> tuple[tuple[Import, str], ...]:
    out = []
    for path in scanned_files():
        for imp in read_imports(path):
            why = violation(imp)
            if why is not None:
                out.append((imp, why))
    return tuple(out)


# ------------------------------------------------------------------------------------------------ tests
def test_every_import_respects_the_layers():
    bad = [
        f"{imp}\n    breaks: {why}" for imp, why in all_violations() if (imp.importer, imp.target) not in KNOWN_BREAKS
    ]
    assert not bad, "layer rule broken (WORKSPACE.md 'Layout'):\n" + "\n".join(bad)


def test_known_breaks_still_exist():
    found = {(imp.importer, imp.target) for imp, _ in all_violations()}
    fixed = sorted(k for k in KNOWN_BREAKS if k not in found)
    assert not fixed, f"these KNOWN_BREAKS no longer break a rule: remove them from tests/test_layers.py: {fixed}"


def test_every_module_is_on_a_floor():
    lost = [module_name(p) for p in scanned_files() if floor_of(module_name(p)) is None]
    assert not lost, f"modules on no floor of LAYERS (tests/test_layers.py): {lost}"


def test_every_floor_member_exists():
    """A typo in LAYERS would silently place nothing."""
    missing = [m for _, ms in LAYERS for m in ms if not _is_module(m) and not (REPO / m).is_dir()]
    assert not missing, f"LAYERS names modules that do not exist: {missing}"


def _layout_rows() -> list[str]:
    text = (REPO / "WORKSPACE.md").read_text()
    section = text.split("## Layout", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| `")]
    assert rows, "WORKSPACE.md 'Layout' has no table rows"
    return rows


def test_workspace_layout_table_follows_the_floors():
    """The table lists the floors lowest first, each row names its floor, and every floor has a row."""
    seen = []
    for row in _layout_rows():
        cells = [c.strip() for c in row.strip("|").split("|")]
        paths = re.findall(r"`([^`]+)`", cells[0])
        if paths == ["tests/"]:
            continue  # tests may import anything
        floors = {floor_of(".".join(Path(p.rstrip("/")).with_suffix("").parts)) for p in paths}
        assert None not in floors and len(floors) == 1, f"WORKSPACE.md row {cells[0]}: paths on floors {floors}"
        floor = floors.pop()
        assert cells[1] == LAYERS[floor][0], (
            f"WORKSPACE.md row {cells[0]}: floor {cells[1]!r}, test says {LAYERS[floor][0]!r}"
        )
        if seen and floor < seen[-1]:
            pytest.fail(
                f"WORKSPACE.md row {cells[0]} (floor {LAYERS[floor][0]!r}) comes after floor {LAYERS[seen[-1]][0]!r}"
            )
        seen.append(floor)
    assert sorted(set(seen)) == list(range(len(LAYERS))), (
        f"floors without a WORKSPACE.md row: {set(range(len(LAYERS))) - set(seen)}"
    )


# ------------------------------------------------------------------------------------------------ the checker itself
def _check(importer: str, target: str, names=None) -> str | None:
    return violation(Import(importer, target, names, "x.py:1"))


def test_the_checker_catches_each_kind_of_break():
    assert _check("amc_jax.data.source", "amc_jax.lerobot") is None
    assert "floor 'labels' may not import floor 'sim'" in _check("amc_jax.labels.cli", "amc_jax.sim.env")
    assert "floor 'nn' may not import floor 'training'" in _check("amc_jax.nn.budget", "amc_jax.training")
    assert "floor 'eval' may not import floor 'entry'" in _check("amc_jax.eval.cli", "amc_jax.train", ("train",))
    assert "nothing else from amc_jax" in _check("amc_jax.lerobot.reader", "amc_jax.atoms")
    assert _check("amc_jax.lerobot.reader", "amc_jax.lerobot.format") is None
    assert "runs without amc_jax" in _check("amc_torch.model", "amc_jax.ops")
    assert "imports no JAX" in _check("amc_torch.model", "jax.numpy")
    assert _check("amc_jax.nn.pi05", "jax.numpy") is None
    assert _check("tools.multihost_cpu", "amc_jax.train", ("train",)) is None
    assert "run function" in _check("tools.multihost_cpu", "amc_jax.train", ("build_model",))
    assert "run function" in _check("amc_jax.quickstart", "amc_jax.train")
    assert "on no floor" in _check("amc_jax.newroom.x", "amc_jax.atoms")
    assert floor_of("amc_jax.newroom") is None and floor_of("amc_jax") == 0
    # imports inside functions, relative imports and configs' sibling imports are all read
    src = "import os\n\ndef f():\n    from ..training import stages\n    from . import amc\n    import jax\n"
    got = {i.target for i in read_imports(REPO / "amc_jax" / "nn" / "probe.py", src)}
    assert got == {"os", "amc_jax.training.stages", "amc_jax.nn.amc", "jax"}
    got = read_imports(REPO / "configs" / "probe.py", "from common import make_config\n")
    assert [(i.target, i.names) for i in got] == [("configs.common", ("make_config",))]
