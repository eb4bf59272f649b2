"""The hierarchical upper loop (paper Sec. "Hierarchy and Action Interface", eq. planner).

At each 1 Hz tick j the planner receives the global task G, the current observation O_j, the previous memory
M_{j-1} and the previous subtask U_{j-1}, and emits (M_j, U_j) ~ p(. | G, O_j, M_{j-1}, U_{j-1}). M_j is a compact
cross-frame anchor (completed events + persistent object state); U_j is U_{j-1} carried forward or a new subtask.
Only U_j reaches the motor policy, so U_j is ALWAYS an element of the family's predefined vocabulary
(`amc_jax.sim.vocab.vocabulary`): whatever a backend returns goes through `constrain`, which maps near-misses onto
the vocabulary or rejects them; a rejected proposal (or a backend exception) carries U_{j-1} forward and is logged.

Difference from the paper (documented on purpose): the backends here do not free-write M_j. The memory update
`update_memory` is deterministic: it appends the completed subtask when U changes and latches the evidence events
that the task-state reader observed in O_j, and merges the reader's object state. The LLM only chooses U_j among
the vocabulary (constrained decoding by scoring every entry, `amc_jax.planner.hf`).

The observation O_j reaches a backend in two forms: as `Evidence` (events + object state read from the scene by a
`TaskStateReader`, used by the scripted backend) and as text inside the fixed prompt (`render_prompt`, used by an
LLM backend). Evidence is rendered to text by `evidence_text`.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
from collections.abc import Callable
from collections.abc import Mapping
from collections.abc import Sequence
from typing import Any
from typing import Protocol
from typing import runtime_checkable

import numpy as np

from amc_jax.conventions import CONTROL_HZ
from amc_jax.sim import vocab as sim_vocab

JSONScalar = str | int | float | bool | None

# ---------------------------------------------------------------------------------------------------------
# Memory, evidence, state


@dataclasses.dataclass(frozen=True)
class Memory:
    """M_j: completed events in the order they happened, and persistent object state (name -> JSON scalar).

    events holds two kinds of entries: "done: <subtask>" when the planner left a subtask, and the names of
    evidence events (e.g. "drawer opened") the first time the reader observed them (latched: never removed).
    """

    events: tuple[str, ...] = ()
    objects: Mapping[str, JSONScalar] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if isinstance(self.events, str) or not all(isinstance(e, str) for e in self.events):
            raise TypeError(f"Memory.events must be a sequence of strings, got {self.events!r}")
        object.__setattr__(self, "events", tuple(self.events))
        if not isinstance(self.objects, Mapping):
            raise TypeError(f"Memory.objects must be a mapping, got {type(self.objects).__name__}")
        object.__setattr__(self, "objects", dict(self.objects))

    def has(self, event: str) -> bool:
        return event in self.events

    def count_done(self, subtask: str) -> int:
        return sum(e == done_event(subtask) for e in self.events)


def done_event(subtask: str) -> str:
    return f"done: {subtask}"


@dataclasses.dataclass(frozen=True)
class Evidence:
    """What a task-state reader observed in O_j: events (name -> currently true) and object state."""

    events: Mapping[str, bool] = dataclasses.field(default_factory=dict)
    objects: Mapping[str, JSONScalar] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "events", {str(k): bool(v) for k, v in dict(self.events).items()})
        object.__setattr__(self, "objects", dict(self.objects))


@runtime_checkable
@runtime_checkable  # checkable as an annotation by the test suite's runtime checks
class TaskStateReader(Protocol):
    """Reads the task state of a scene (e.g. a `SimEnv`) into `Evidence`, through the env's public API only."""

    def read(self, env: Any) -> Evidence: ...


@dataclasses.dataclass(frozen=True)
class PlannerState:
    """Everything the planner carries between ticks: M_{j-1}, U_{j-1} and the tick index j."""

    memory: Memory = dataclasses.field(default_factory=Memory)
    prev_subtask: str | None = None
    tick: int = 0


@dataclasses.dataclass(frozen=True)
class PlannerOutput:
    """One tick's result. source: "backend" (accepted as returned), "mapped" (near-miss mapped onto the
    vocabulary), "carried" (proposal rejected or backend failed: U_{j-1} carried forward)."""

    subtask: str
    memory: Memory
    changed: bool
    tick: int
    source: str
    prompt: str


@dataclasses.dataclass(frozen=True)
class PlannerLogEntry:
    tick: int
    kind: str  # "mapped", "rejected", "exception"
    detail: str


def update_memory(memory: Memory, prev_subtask: str | None, subtask: str, evidence: Evidence) -> Memory:
    """M_j from M_{j-1}: record the left subtask, latch newly observed events, merge object state."""
    events = list(memory.events)
    if prev_subtask is not None and subtask != prev_subtask:
        events.append(done_event(prev_subtask))
    for name, on in evidence.events.items():
        if on and name not in events:
            events.append(name)
    return Memory(events=tuple(events), objects={**memory.objects, **evidence.objects})


# ---------------------------------------------------------------------------------------------------------
# The fixed prompt template

PROMPT_TEMPLATE = """\
You are the task planner of a dual-arm robot. Every second you choose the subtask the robot executes next.
Keep the previous subtask until the observation shows it is finished.
Global task: {task}
Allowed subtasks:
{options}
Completed events: {events}
Object state: {objects}
Previous subtask: {prev}
Current observation: {observation}
Answer with exactly one allowed subtask.
Next subtask:"""


def _fmt_value(v: JSONScalar) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}"
    return "none" if v is None else str(v)


def evidence_text(evidence: Evidence) -> str:
    """The observation as the prompt shows it: "<event>: yes|no; ...; <object>: <value>; ..." (sorted keys)."""
    parts = [f"{k}: {_fmt_value(v)}" for k, v in sorted(evidence.events.items())]
    parts += [f"{k}: {_fmt_value(v)}" for k, v in sorted(evidence.objects.items())]
    return "; ".join(parts) if parts else "nothing new"


def render_prompt(
    task: str,
    observation_text: str,
    memory: Memory,
    prev_subtask: str | None,
    vocabulary: Sequence[str],
) -> str:
    """The exact text an LLM backend sees (`PROMPT_TEMPLATE`); the answer is scored as " " + subtask after it.

    The allowed subtasks are listed one per line as "- <subtask>" in vocabulary order; completed events joined by
    "; " in the order they happened ("none" if empty); object state as "key: value" sorted by key ("none");
    previous subtask "none" on the first tick.
    """
    if not vocabulary:
        raise ValueError("render_prompt needs a non-empty vocabulary")
    for name, text in (("task", task), ("observation_text", observation_text)):
        if not isinstance(text, str):
            raise TypeError(f"render_prompt: {name} must be a string, got {type(text).__name__}")
    objects = "; ".join(f"{k}: {_fmt_value(v)}" for k, v in sorted(memory.objects.items()))
    return PROMPT_TEMPLATE.format(
        task=" ".join(task.split()),
        options="\n".join(f"- {s}" for s in vocabulary),
        events="; ".join(memory.events) if memory.events else "none",
        objects=objects or "none",
        prev=prev_subtask if prev_subtask is not None else "none",
        observation=" ".join(observation_text.split()) or "nothing new",
    )


# ---------------------------------------------------------------------------------------------------------
# Constrained decoding of a backend's proposal


@dataclasses.dataclass(frozen=True)
class Proposal:
    """A backend's answer: a free-form choice, one score per vocabulary entry (higher = better), or both
    (scores win). `detail` is free text for the log."""

    choice: str | None = None
    scores: Sequence[float] | None = None
    detail: str = ""


FUZZY_MIN_RATIO = 0.85  # difflib ratio a near-miss string needs to be mapped onto a vocabulary entry
FUZZY_MARGIN = 0.03  # ... and by how much it must beat the runner-up (else it is ambiguous and rejected)


def _normalize(text: str) -> str:
    text = text.lower().strip()
    text = re.sub(r"^\s*(next subtask|subtask|answer)\s*:\s*", "", text)
    text = re.sub(r"^[\s\-\*\d\.\)]*", "", text)  # list markers "- ", "3. "
    text = re.sub(r"[^a-z0-9 ]+", " ", text)
    return " ".join(text.split())


def constrain(raw: Any, vocabulary: Sequence[str]) -> tuple[str | None, str, str]:
    """Map a backend's raw proposal onto the vocabulary. Returns (subtask or None, how, reason).

    how: "exact" (an element as is), "scores" (argmax of per-entry scores), "mapped" (same words after
    normalization, or a unique near-miss with difflib ratio >= FUZZY_MIN_RATIO beating the runner-up by
    FUZZY_MARGIN), "rejected"
    (anything else: empty / non-string / ambiguous / far strings, scores of the wrong length or not finite).
    """
    if not vocabulary:
        raise ValueError("constrain needs a non-empty vocabulary")
    vocabulary = list(vocabulary)
    if isinstance(raw, Proposal):
        if raw.scores is not None:
            return constrain_scores(raw.scores, vocabulary)
        raw = raw.choice
    if raw is None:
        return None, "rejected", "no proposal"
    if isinstance(raw, (bytes, bool, int, float, np.number)):
        return None, "rejected", f"proposal of type {type(raw).__name__} is neither a string nor scores"
    if not isinstance(raw, str):
        try:
            return constrain_scores(raw, vocabulary)
        except TypeError:
            return None, "rejected", f"proposal of type {type(raw).__name__} is neither a string nor scores"
    if raw in vocabulary:
        return raw, "exact", ""
    norm = _normalize(raw)
    if not norm:
        return None, "rejected", f"empty proposal {raw!r}"
    normed = [_normalize(v) for v in vocabulary]
    if norm in normed:
        return vocabulary[normed.index(norm)], "mapped", f"{raw!r} normalized"
    ratios = sorted(((difflib.SequenceMatcher(None, norm, v).ratio(), i) for i, v in enumerate(normed)), reverse=True)
    best, i = ratios[0]
    second = ratios[1][0] if len(ratios) > 1 else 0.0
    if best >= FUZZY_MIN_RATIO and best - second >= FUZZY_MARGIN:
        return vocabulary[i], "mapped", f"{raw!r} ~ {vocabulary[i]!r} (ratio {best:.2f})"
    return None, "rejected", f"{raw!r} is not in the vocabulary (closest {vocabulary[i]!r}, ratio {best:.2f})"


def constrain_scores(scores: Any, vocabulary: Sequence[str]) -> tuple[str | None, str, str]:
    """argmax over per-entry scores (first on ties); -inf entries are allowed (masked), NaN/+inf are not."""
    try:
        s = np.asarray(scores, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TypeError(f"scores are not numeric: {e}") from e
    if s.dtype == object:
        raise TypeError("scores are not numeric")
    if s.shape != (len(vocabulary),):
        return None, "rejected", f"scores of shape {s.shape}, expected ({len(vocabulary)},)"
    if np.isnan(s).any() or np.isposinf(s).any() or not np.isfinite(s).any():
        return None, "rejected", f"scores are not usable (NaN, +inf or all -inf): {s.tolist()}"
    i = int(np.argmax(s))
    return vocabulary[i], "scores", f"argmax of scores ({s[i]:.4g})"


# ---------------------------------------------------------------------------------------------------------
# Backends and the loop


@runtime_checkable
@runtime_checkable  # checkable as an annotation by the test suite's runtime checks
class PlannerBackend(Protocol):
    """propose(prompt, vocabulary, state, evidence) -> str | scores (len(vocabulary),) | Proposal.

    prompt is `render_prompt`'s text; state is the PlannerState of the previous tick (M_{j-1}, U_{j-1}, j);
    evidence is the reader's view of O_j (an empty Evidence when the observation came as text).
    """

    def propose(self, prompt: str, vocabulary: Sequence[str], state: PlannerState, evidence: Evidence) -> Any: ...


class Planner:
    """The 1 Hz upper loop for one episode of one task family.

    family picks the vocabulary (`amc_jax.sim.vocab.vocabulary`, never a second list). reader turns an observation
    (e.g. a SimEnv) into Evidence; without one, `tick` accepts Evidence or a text observation. initial_subtask is
    what is carried when the very first proposal is rejected (default: the vocabulary's first entry), so the
    output is an element of the vocabulary from tick 0 on.
    """

    def __init__(
        self,
        family: str,
        task: str,
        backend: PlannerBackend,
        *,
        reader: TaskStateReader | None = None,
        initial_subtask: str | None = None,
        state: PlannerState | None = None,
    ):
        self.family = family
        self.vocabulary = sim_vocab.vocabulary(family)
        if not isinstance(task, str) or not task.strip():
            raise ValueError(f"Planner needs the global task text G, got {task!r}")
        self.task = task
        if not callable(getattr(backend, "propose", None)):
            raise TypeError(f"backend {type(backend).__name__} has no propose(prompt, vocabulary, state, evidence)")
        self.backend = backend
        self.reader = reader
        initial = self.vocabulary[0] if initial_subtask is None else initial_subtask
        if initial not in self.vocabulary:
            raise ValueError(f"initial_subtask {initial!r} is not in the {family} vocabulary {self.vocabulary}")
        self.initial_subtask = initial
        self.state = state if state is not None else PlannerState()
        if self.state.prev_subtask is not None and self.state.prev_subtask not in self.vocabulary:
            raise ValueError(f"state.prev_subtask {self.state.prev_subtask!r} is not in the {family} vocabulary")
        self.log: list[PlannerLogEntry] = []

    def _evidence_and_text(self, observation: Any) -> tuple[Evidence, str]:
        if isinstance(observation, Evidence):
            return observation, evidence_text(observation)
        if isinstance(observation, str):
            return Evidence(), observation
        if self.reader is None:
            raise TypeError(
                f"Planner.tick got a {type(observation).__name__} observation but has no reader; pass reader= "
                "or give Evidence / text"
            )
        ev = self.reader.read(observation)
        if not isinstance(ev, Evidence):
            raise TypeError(f"{type(self.reader).__name__}.read returned {type(ev).__name__}, not Evidence")
        return ev, evidence_text(ev)

    def query(self, observation: Any, state: PlannerState | None = None) -> PlannerOutput:
        """One planner query from `state` (default: the current one) without advancing the loop."""
        state = self.state if state is None else state
        evidence, text = self._evidence_and_text(observation)
        prompt = render_prompt(self.task, text, state.memory, state.prev_subtask, self.vocabulary)
        carried = state.prev_subtask if state.prev_subtask is not None else self.initial_subtask
        try:
            raw = self.backend.propose(prompt, self.vocabulary, state, evidence)
            choice, how, reason = constrain(raw, self.vocabulary)
        except Exception as e:  # a failing backend must not stop the robot: carry U_{j-1}
            choice, how, reason = None, "exception", f"{type(e).__name__}: {e}"
        if choice is None:
            self.log.append(PlannerLogEntry(state.tick, "exception" if how == "exception" else "rejected", reason))
            subtask, source = carried, "carried"
        else:
            if how == "mapped":
                self.log.append(PlannerLogEntry(state.tick, "mapped", reason))
            subtask, source = choice, ("mapped" if how == "mapped" else "backend")
        if subtask not in self.vocabulary:  # the invariant this module exists for (not an assert: kept under -O)
            raise RuntimeError(f"planner produced {subtask!r} outside the {self.family} vocabulary")
        memory = update_memory(state.memory, state.prev_subtask, subtask, evidence)
        changed = state.prev_subtask is not None and subtask != state.prev_subtask
        return PlannerOutput(subtask, memory, changed, state.tick, source, prompt)

    def tick(self, observation: Any) -> PlannerOutput:
        """Advance the loop by one tick: query, then commit (M_j, U_j) as the state of the next tick."""
        out = self.query(observation)
        self.state = PlannerState(memory=out.memory, prev_subtask=out.subtask, tick=self.state.tick + 1)
        return out

    def reset(self, state: PlannerState | None = None) -> None:
        self.state = state if state is not None else PlannerState()
        self.log = []


# ---------------------------------------------------------------------------------------------------------
# Closed-loop hook

# the motor policy's control rate is conventions.CONTROL_HZ; the planner runs at 1 Hz of env time
PLANNER_PERIOD_STEPS = CONTROL_HZ


def planner_subtask_source(
    planner: Planner | Callable[[Any], Planner], *, period_steps: int = PLANNER_PERIOD_STEPS
) -> Callable[[Any, Any, int], str]:
    """A callable (env, obs, t) -> subtask for closed-loop evaluation, replacing the oracle subtask.

    planner: a `Planner`, or a factory env -> Planner (e.g. `amc_jax.planner.scripted.scripted_planner`) called at
    the start of every episode, for task texts that depend on the layout (fruit). t is the control step (30 Hz);
    the planner ticks on the first call of an episode and then whenever t has advanced by period_steps (1 Hz of
    env time) since its last tick, reading env through its reader (or obs, if it is Evidence / text and the
    planner has no reader); between ticks the current subtask is returned unchanged. A new episode starts when
    t goes back (the env's step counter restarts at reset): a given Planner is then reset, a factory called again.
    `source.planner` is the planner of the current episode.
    """
    if period_steps < 1:
        raise ValueError(f"period_steps must be >= 1, got {period_steps}")
    factory = None if isinstance(planner, Planner) else planner
    if factory is not None and not callable(factory):
        raise TypeError(f"planner_subtask_source needs a Planner or a factory env -> Planner, got {type(planner)}")
    box: dict[str, Any] = {"last_tick_t": None, "last_t": None, "subtask": None}

    def source(env: Any, obs: Any, t: int) -> str:
        t = int(t)
        new_episode = box["last_t"] is None or t < box["last_t"]
        if new_episode:
            if factory is not None:
                made = factory(env)
                if not isinstance(made, Planner):
                    raise TypeError(f"the planner factory returned {type(made).__name__}, not a Planner")
                source.planner = made
            elif box["last_t"] is not None:
                source.planner.reset()
            box["last_tick_t"] = None
        box["last_t"] = t
        p = source.planner
        if box["last_tick_t"] is None or t - box["last_tick_t"] >= period_steps:
            observation = env if p.reader is not None else obs
            box["subtask"] = p.tick(observation).subtask
            box["last_tick_t"] = t
        return box["subtask"]

    source.planner = planner if factory is None else None  # type: ignore[attr-defined]
    return source
