"""Task families, their global task texts and the predefined subtask vocabulary.

Shared by the simulation (subtask text recorded per segment), the planner (its output is
constrained to these strings) and evaluation. A subtask string is what reaches the motor
policy as its prompt; nothing else does (paper, Sec. Hierarchy).
"""

from __future__ import annotations

import itertools

FAMILIES = ("atomic", "fruit", "plug", "vase")

FRUITS = ("apple", "banana", "lime", "kiwi")  # distinct colour and shape (sphere, capsule, ellipsoid, cylinder)
BOX_COLORS = ("blue", "pink", "gray")
ARM_WORDS = ("right", "left")

TASK_TEXT = {
    "atomic": "perform the atomic motion",
    "fruit": "sort the fruits into the boxes",
    "plug": "open the drawer, take out the plug and insert it into the socket",
    "vase": "wipe the vase clean",
}


def fruit_pick(fruit: str, arm: str) -> str:
    return f"pick up the {fruit} with the {arm} arm"


def fruit_place(fruit: str, color: str) -> str:
    return f"place the {fruit} in the {color} box"


PLUG_SUBTASKS = (
    "open the drawer",
    "pick up the plug",
    "reorient the plug",
    "align the plug with the socket",
    "insert the plug into the socket",
)

VASE_SUBTASKS = (
    "stabilize the vase with the left arm",
    "rotate the vase",
    "wipe the vase",
    "return the vase",
)

FRUIT_SUBTASKS = tuple(
    [fruit_pick(f, a) for f, a in itertools.product(FRUITS, ARM_WORDS)]
    + [fruit_place(f, c) for f, c in itertools.product(FRUITS, BOX_COLORS)]
)

SUBTASKS: dict[str, tuple[str, ...]] = {
    "fruit": FRUIT_SUBTASKS,
    "plug": PLUG_SUBTASKS,
    "vase": VASE_SUBTASKS,
}

# Maximum task-progress points per family (paper: Plug 4, Vase 5; fruit scores one point per object).
MAX_POINTS = {"plug": 4, "vase": 5}


def vocabulary(family: str) -> tuple[str, ...]:
    """The subtask strings a planner may emit for ``family``."""
    if family not in SUBTASKS:
        raise KeyError(f"unknown task family {family!r}; known: {sorted(SUBTASKS)}")
    return SUBTASKS[family]
