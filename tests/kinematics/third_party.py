"""The example robots' MJCF models for the tests: the generator is `tools/example_robot_models.py` (shipped for users,
documented in the README); this module re-exports it and adds `spec_path`.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = REPO / "examples" / "robots"

_spec = importlib.util.spec_from_file_location("example_robot_models", REPO / "tools" / "example_robot_models.py")
_tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_tool)

aloha_xml, panda_xml, iiwa_xml, write_model = _tool.aloha_xml, _tool.panda_xml, _tool.iiwa_xml, _tool.write_model
PANDA_FRAMES, PANDA_RANGES, IIWA_FRAMES = _tool.PANDA_FRAMES, _tool.PANDA_RANGES, _tool.IIWA_FRAMES


def spec_path(name: str) -> Path:
    """The committed example spec examples/robots/NAME.json."""
    return EXAMPLES / f"{name}.json"
