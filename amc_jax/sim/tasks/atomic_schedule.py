"""The balanced command schedule of the atomic family: which atom(s) each arm runs in the i-th generated episode.

A dataset of N atomic episodes should cover every atom of both arms and every compatible dual (SPEC section 2: two
distinct atoms, neither hold, not an opposite pair) in equal counts, and a small one (the quickstart's 24) should
already leave no atom empty. Random draws do neither, so the generator numbers its episodes and this schedule maps
the number to a command cell per arm:

  kind     episode i runs arm kinds KINDS[arm][i % 6]: right S S D D S H, left S D S D H S, so the (right, left)
           kinds (S, S), (S, D), (D, S), (D, D), (S, H), (H, S) each occur once per six episodes: an arm runs a
           single (S) half of the time, a dual (D) a third, and holds (H) while the other arm moves a sixth;
  single   the arm's n-th single episode runs SINGLES[arm][n % 12], the 12 motion atoms; the left list is the
           right one shifted by 6, so the arms differ (24 episodes run every single atom of both arms once);
  dual     the arm's n-th dual episode runs DUALS[arm][n % 60]: the 60 compatible pairs as 10 rounds of 6 pairs,
           each round a perfect matching of the 12 motion atoms (every atom once per round, so 6 dual episodes of an
           arm already touch all 12 atoms; 24 episodes give each arm 8); the left arm walks the rounds in reverse;
  scene    episode i starts in the scene SCENES[(i + i // 6) % 6] (None: the empty table; else that task family's
           objects): half the episodes have objects, and the shift every six episodes lets each kind combination
           meet every scene once per 36 episodes.

The rounds are a 1-factorization of K12 minus the opposite-pair matching, from the round-robin (circle) method on
11 points plus one fixed point: round r pairs (fixed, r) and (r + k, r - k) mod 11 for k = 1..5. Round 0 is relabeled
onto the six opposite pairs and dropped; the remaining 10 rounds partition the 60 compatible pairs.
"""

from __future__ import annotations

from amc_jax import atoms

ROUND_ROBIN_POINTS = 11  # plus one fixed point: 12 motion atoms
KINDS = {"right": "SSDDSH", "left": "SDSDHS"}
SCENES = (None, "fruit", None, "plug", None, "vase")


def _round_robin() -> list[list[tuple[int, int]]]:
    """The 11 perfect matchings of K12 (points 0..10 and the fixed point 11) by the circle method."""
    n = ROUND_ROBIN_POINTS
    rounds = []
    for r in range(n):
        pairs = [(n, r)] + [((r + k) % n, (r - k) % n) for k in range(1, (n + 1) // 2)]
        rounds.append(pairs)
    return rounds


def dual_rounds() -> tuple[tuple[tuple[int, int], ...], ...]:
    """10 perfect matchings of the 12 motion atoms into compatible pairs (sorted atom indices per pair)."""
    rounds = _round_robin()
    # Relabel points so that round 0's pairs are exactly the opposite pairs (+x,-x), (+y,-y), ... (+rz,-rz).
    label = {}
    for j, (a, b) in enumerate(rounds[0]):
        label[a], label[b] = 2 * j, 2 * j + 1
    out = []
    for pairs in rounds[1:]:
        out.append(tuple(tuple(sorted((label[a], label[b]))) for a, b in pairs))
    return tuple(out)


DUAL_ROUNDS = dual_rounds()
_MOTION = tuple(range(atoms.HOLD))
SINGLES = {"right": _MOTION, "left": _MOTION[6:] + _MOTION[:6]}
DUALS = {
    "right": tuple(p for rnd in DUAL_ROUNDS for p in rnd),
    "left": tuple(p for rnd in reversed(DUAL_ROUNDS) for p in rnd),
}


def _count_before(pattern: str, kind: str, index: int) -> int:
    """How many of the episodes 0 .. index - 1 run `kind` under the repeating pattern."""
    full, rest = divmod(index, len(pattern))
    return full * pattern.count(kind) + pattern[:rest].count(kind)


def arm_cell(index: int, arm: str, *, mixed_pairs: bool = True) -> list[int]:
    """Atoms arm `arm` runs in episode `index`: [k] (single), [a, b] (dual), [] (hold)."""
    if index < 0:
        raise ValueError(f"episode index must be >= 0, got {index}")
    if arm not in KINDS:
        raise ValueError(f"unknown arm {arm!r}; expected one of {tuple(KINDS)}")
    pattern = KINDS[arm]
    kind = pattern[index % len(pattern)]
    n = _count_before(pattern, kind, index)
    if kind == "H":
        return []
    if kind == "S":
        return [SINGLES[arm][n % len(SINGLES[arm])]]
    duals = DUALS[arm] if mixed_pairs else tuple(p for p in DUALS[arm] if not is_mixed(p))
    return list(duals[n % len(duals)])


def episode_commands(index: int, *, mixed_pairs: bool = True) -> dict[str, list[int]]:
    """{arm: atoms} for every arm that moves in episode `index` (holding arms left out, as AtomicTask stores them)."""
    cells = {arm: arm_cell(index, arm, mixed_pairs=mixed_pairs) for arm in atoms.ARMS}
    return {arm: ks for arm, ks in cells.items() if ks}


def episode_scene(index: int) -> str | None:
    """The task family whose objects episode `index` starts among (None: the empty table)."""
    return SCENES[(index + index // len(SCENES)) % len(SCENES)]


def is_mixed(pair) -> bool:
    """A pair of one translation and one rotation atom."""
    return len(pair) == 2 and len({atoms.SIGNED_COMPONENTS[k][0] for k in pair}) == 2
