"""The per-arm atomic vocabulary (paper eq. for A; SPEC section 1, "atoms").

Every room (labels, codebooks, prompts, evaluation, simulation) takes atom order, names and
opposite pairs from here, so the index of an atom means the same thing everywhere.

Order: +x, -x, +y, -y, +z, -z, +rx, -rx, +ry, -ry, +rz, -rz, hold. Signed components are in the
robot's base frame: x forward, y to the robot's left, z up; rotations are right-handed about
those axes (the spatial rotation log of R_h R_0^T). Arm order in every ordered pair is
[right, left].
"""

from __future__ import annotations

import numpy as np

NUM_ATOMS = 13
HOLD = 12
ARMS = ("right", "left")  # SPEC: every ordered pair is [right, left]

ATOM_NAMES = ("+x", "-x", "+y", "-y", "+z", "-z", "+rx", "-rx", "+ry", "-ry", "+rz", "-rz", "hold")
ATOM_INDEX = {name: i for i, name in enumerate(ATOM_NAMES)}

# opposite[k] is the index of k's opposite atom, or -1 for hold.
OPPOSITE = np.array([1, 0, 3, 2, 5, 4, 7, 6, 9, 8, 11, 10, -1], dtype=np.int32)

# The 12 signed components, as (kind, axis, sign): kind 0 = translation, 1 = rotation.
SIGNED_COMPONENTS = tuple((k // 6, (k % 6) // 2, 1 if k % 2 == 0 else -1) for k in range(12))

# Natural-language phrases for templated atomic prompts. Rotations name the signed axis in
# plain words so prompts stay unambiguous for any arm.
ATOM_PHRASES = {
    "+x": "move the {arm} arm forward",
    "-x": "move the {arm} arm backward",
    "+y": "move the {arm} arm left",
    "-y": "move the {arm} arm right",
    "+z": "move the {arm} arm up",
    "-z": "move the {arm} arm down",
    "+rx": "roll the {arm} wrist counterclockwise",
    "-rx": "roll the {arm} wrist clockwise",
    "+ry": "pitch the {arm} wrist down",
    "-ry": "pitch the {arm} wrist up",
    "+rz": "rotate the {arm} wrist counterclockwise",
    "-rz": "rotate the {arm} wrist clockwise",
    "hold": "hold the {arm} arm still",
}


def is_opposite(a: int, b: int) -> bool:
    """True when atoms a and b are a signed opposite pair (hold has no opposite)."""
    return a != HOLD and int(OPPOSITE[a]) == b


def compatible(a: int, b: int) -> bool:
    """Two atoms can form a dual label: distinct, not opposite, neither is hold."""
    return a != b and a != HOLD and b != HOLD and not is_opposite(a, b)


def atom_prompt(arm_atoms: dict[str, int | None]) -> str:
    """Templated atomic prompt for one or both arms, e.g. {"right": 4} -> "move the right arm up".

    A dual-arm prompt joins the right-arm phrase and the left-arm phrase with " and " (right first).
    """
    parts = []
    for arm in ARMS:
        k = arm_atoms.get(arm)
        if k is None:
            continue
        if arm not in ARMS:
            raise ValueError(f"unknown arm {arm!r}; expected one of {ARMS}")
        parts.append(ATOM_PHRASES[ATOM_NAMES[k]].format(arm=arm))
    if not parts:
        raise ValueError("atom_prompt needs at least one arm with an atom")
    return " and ".join(parts)
