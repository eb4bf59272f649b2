"""The README's openpi-client install line names every package the client's modules import (checked in a fresh
venv for issue 30: `--no-deps openpi-client` alone fails on typing_extensions, websockets, numpy, msgpack)."""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[2] / "README.md"
PIP_NAME = {"typing_extensions": "typing_extensions", "websockets": "websockets", "numpy": "numpy",
            "msgpack": "msgpack"}  # fmt: skip


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.add(node.module.split(".")[0])
    return out


def test_readme_install_line_lists_what_the_client_imports():
    line = next(m for m in re.findall(r"pip install [^\n]*", README.read_text()) if "openpi-client" in m)
    words = line.split()
    assert "--no-deps" in words  # the wheel's numpy<2 pin would downgrade numpy
    client = pytest.importorskip("openpi_client")
    root = Path(client.__file__).parent
    third_party = set()
    for name in ("websocket_client_policy.py", "msgpack_numpy.py", "base_policy.py"):
        third_party |= _imports(root / name)
    third_party -= set(sys.stdlib_module_names) | {"openpi_client", "__future__"}
    assert third_party <= set(PIP_NAME), third_party  # a new dependency: add it to the README line and here
    missing = [PIP_NAME[m] for m in sorted(third_party) if PIP_NAME[m] not in words]
    assert not missing, f"README's client install line lacks {missing}: {line}"
