"""Planner core: the vocabulary constraint under adversarial backends, memory across ticks, the prompt, the hook."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings
from hypothesis import strategies as st

from amc_jax.planner import core
from amc_jax.planner.core import Evidence
from amc_jax.planner.core import Memory
from amc_jax.planner.core import Planner
from amc_jax.planner.core import PlannerState
from amc_jax.planner.core import Proposal
from amc_jax.sim import vocab
from amc_jax.typing import unchecked

PLUG = vocab.vocabulary("plug")
FAMILIES = sorted(vocab.SUBTASKS)


class Replay:
    """Backend returning a fixed list of proposals, one per call (an exception instance is raised)."""

    def __init__(self, answers):
        self.answers = list(answers)
        self.calls = []

    def propose(self, prompt, vocabulary, state, evidence):
        self.calls.append((prompt, tuple(vocabulary), state, evidence))
        a = self.answers.pop(0)
        if isinstance(a, BaseException):
            raise a
        return a


ADVERSARIAL = [
    "",
    "   ",
    "unplug the robot",
    "open the drawer and pick up the plug",  # two subtasks at once
    "pick up the fruit",
    None,
    42,
    3.5,
    True,
    b"open the drawer",
    ["open the drawer"],
    {"subtask": "open the drawer"},
    [0.1, 0.2],  # scores of the wrong length
    [float("nan")] * 5,
    [float("inf"), 0, 0, 0, 0],
    [-math.inf] * 5,
    np.zeros((5, 1)),
    Proposal(),
    Proposal(choice="close the drawer"),
    RuntimeError("backend crashed"),
    KeyError("missing"),
]


@pytest.mark.parametrize("bad", ADVERSARIAL, ids=lambda x: repr(x)[:30])
def test_rejected_proposal_carries_previous_subtask(bad):
    prev = "reorient the plug"
    p = Planner("plug", vocab.TASK_TEXT["plug"], Replay([bad]), state=PlannerState(Memory(), prev, 3))
    out = p.tick("nothing new")
    assert out.subtask == prev and out.source == "carried" and not out.changed
    assert len(p.log) == 1 and p.log[0].kind in ("rejected", "exception") and p.log[0].tick == 3
    if isinstance(bad, BaseException):
        assert p.log[0].kind == "exception" and type(bad).__name__ in p.log[0].detail
    assert p.state.prev_subtask == prev and p.state.tick == 4


def test_first_tick_rejection_emits_initial_subtask():
    p = Planner("vase", vocab.TASK_TEXT["vase"], Replay(["dance"]))
    assert p.tick("x").subtask == vocab.vocabulary("vase")[0]
    p = Planner("vase", vocab.TASK_TEXT["vase"], Replay(["dance"]), initial_subtask="rotate the vase")
    assert p.tick("x").subtask == "rotate the vase"
    with pytest.raises(ValueError, match="not in the vase vocabulary"):
        Planner("vase", vocab.TASK_TEXT["vase"], Replay([]), initial_subtask="open the drawer")


@pytest.mark.parametrize(
    "raw, expected",
    [
        ("Open the drawer.", "open the drawer"),
        ("  next subtask: insert the plug into the socket\n", "insert the plug into the socket"),
        ("- pick up the plug", "pick up the plug"),
        ("3. reorient the plug", "reorient the plug"),
        ("align the plug with the sockett", "align the plug with the socket"),
        ("insert the plug in to the socket", "insert the plug into the socket"),
    ],
)
def test_near_miss_strings_are_mapped_and_logged(raw, expected):
    p = Planner("plug", vocab.TASK_TEXT["plug"], Replay([raw]), state=PlannerState(Memory(), "open the drawer", 0))
    out = p.tick("x")
    assert out.subtask == expected and out.source == "mapped"
    assert [e.kind for e in p.log] == ["mapped"]


def test_ambiguous_near_miss_is_rejected():
    # equally close to "... with the right arm" and "... with the left arm"
    sub, how, reason = core.constrain("pick up the apple with the arm", vocab.vocabulary("fruit"))
    assert sub is None and how == "rejected" and "not in the vocabulary" in reason


def test_scores_pick_the_argmax_and_allow_masked_entries():
    s = [-math.inf, -3.0, -1.0, -1.0, -9.0]
    assert core.constrain(s, PLUG) == ("reorient the plug", "scores", core.constrain(s, PLUG)[2])  # first of ties
    p = Planner("plug", vocab.TASK_TEXT["plug"], Replay([np.array(s)]))
    out = p.tick("x")
    assert out.subtask == "reorient the plug" and out.source == "backend" and p.log == []


@settings(max_examples=150, deadline=None)
@given(
    fam=st.sampled_from(FAMILIES),
    answers=st.lists(
        st.one_of(
            st.text(max_size=40),
            st.sampled_from(sum((list(vocab.vocabulary(f)) for f in FAMILIES), [])),
            st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=25),
            st.none(),
            st.integers(),
        ),
        min_size=1,
        max_size=6,
    ),
)
def test_output_always_in_vocabulary(fam, answers):
    """Whatever a backend returns, every tick's subtask is an element of the family's vocabulary."""
    voc = vocab.vocabulary(fam)
    p = Planner(fam, vocab.TASK_TEXT[fam], Replay(answers))
    for _ in answers:
        out = p.tick("x")
        assert out.subtask in voc
        assert out.prompt.count("\n- ") == len(voc)


def test_memory_accumulates_events_and_persists_object_state():
    seq = ["open the drawer", "open the drawer", "pick up the plug", "garbage", "reorient the plug"]
    evidence = [
        Evidence({"drawer opened": False}, {"drawer": "closed"}),
        Evidence({"drawer opened": True}, {"drawer": "open"}),
        Evidence({"drawer opened": True, "plug grasped": False}, {"plug": "free"}),
        Evidence({"plug grasped": True}, {"plug": "held"}),
        Evidence({"plug grasped": True}, {}),
    ]
    backend = Replay(seq)
    p = Planner("plug", vocab.TASK_TEXT["plug"], backend)
    outs = [p.tick(e) for e in evidence]
    assert [o.subtask for o in outs] == [
        "open the drawer", "open the drawer", "pick up the plug", "pick up the plug", "reorient the plug"
    ]  # fmt: skip
    assert [o.changed for o in outs] == [False, False, True, False, True]
    assert p.state.memory.events == (
        "drawer opened",
        "done: open the drawer",
        "plug grasped",
        "done: pick up the plug",
    )
    # object state persists when later evidence does not mention it, and is overwritten when it does
    assert p.state.memory.objects == {"drawer": "open", "plug": "held"}
    # the backend saw M_{j-1} and U_{j-1}, not the new ones
    _, _, st2, _ = backend.calls[2]
    assert st2.prev_subtask == "open the drawer" and st2.memory.events == ("drawer opened",) and st2.tick == 2
    assert "Previous subtask: open the drawer" in backend.calls[2][0]
    assert "Completed events: drawer opened\n" in backend.calls[2][0]
    assert p.state.tick == 5


def test_query_does_not_advance_the_loop():
    p = Planner("plug", vocab.TASK_TEXT["plug"], Replay(["pick up the plug"]))
    before = p.state
    out = p.query("x")
    assert out.subtask == "pick up the plug" and p.state is before


def test_prompt_template_is_exact():
    mem = Memory(("drawer opened", "done: open the drawer"), {"plug": "held", "drawer": "open"})
    text = core.render_prompt("open  the drawer,\n take out", "plug grasped: yes", mem, "pick up the plug", PLUG)
    expected = (
        "You are the task planner of a dual-arm robot. Every second you choose the subtask the robot executes next.\n"
        "Keep the previous subtask until the observation shows it is finished.\n"
        "Global task: open the drawer, take out\n"
        "Allowed subtasks:\n"
        "- open the drawer\n- pick up the plug\n- reorient the plug\n- align the plug with the socket\n"
        "- insert the plug into the socket\n"
        "Completed events: drawer opened; done: open the drawer\n"
        "Object state: drawer: open; plug: held\n"
        "Previous subtask: pick up the plug\n"
        "Current observation: plug grasped: yes\n"
        "Answer with exactly one allowed subtask.\n"
        "Next subtask:"
    )
    assert text == expected
    first = core.render_prompt("g", "", Memory(), None, PLUG)
    assert "Completed events: none\nObject state: none\nPrevious subtask: none\n" in first
    assert "Current observation: nothing new" in first
    with pytest.raises(ValueError, match="non-empty vocabulary"):
        core.render_prompt("g", "o", Memory(), None, [])


def test_evidence_text_sorted_and_formatted():
    ev = Evidence({"b": True, "a": False}, {"turns": 1, "x": 0.12345, "z": None})
    assert core.evidence_text(ev) == "a: no; b: yes; turns: 1; x: 0.123; z: none"
    assert core.evidence_text(Evidence()) == "nothing new"


def test_bad_construction_errors():
    with pytest.raises(KeyError, match="unknown task family"):
        Planner("kitchen", "g", Replay([]))
    with pytest.raises(ValueError, match="global task"):
        Planner("plug", "  ", Replay([]))
    with unchecked(), pytest.raises(TypeError, match="no propose"):  # the annotation would answer first
        Planner("plug", "g", object())
    with pytest.raises(ValueError, match="prev_subtask"):
        Planner("plug", "g", Replay([]), state=PlannerState(Memory(), "wipe the vase", 0))
    with unchecked(), pytest.raises(TypeError, match="no reader"):
        Planner("plug", "g", Replay(["open the drawer"])).tick(object())
    with unchecked(), pytest.raises(TypeError, match="sequence of strings"):
        Memory("drawer opened")


class CountingReader:
    def __init__(self):
        self.reads = []

    def read(self, env):
        self.reads.append(env["t"])
        return Evidence({"drawer opened": env["t"] >= 60})


class OpenThenPick:
    def propose(self, prompt, vocabulary, state, evidence):
        return "pick up the plug" if evidence.events["drawer opened"] else "open the drawer"


def test_subtask_source_ticks_at_one_hz_of_env_time():
    reader = CountingReader()
    planner = Planner("plug", vocab.TASK_TEXT["plug"], OpenThenPick(), reader=reader)
    src = core.planner_subtask_source(planner)
    got = [src({"t": t}, None, t) for t in range(0, 100, 10)]  # a chunked policy calls every 10 steps
    assert reader.reads == [0, 30, 60, 90]
    assert got == ["open the drawer"] * 6 + ["pick up the plug"] * 4
    assert planner.state.tick == 4
    # a new episode (t goes back) resets the planner
    assert src({"t": 0}, None, 0) == "open the drawer" and planner.state.tick == 1
    assert planner.state.memory.events == ()
    with pytest.raises(ValueError, match="period_steps"):
        core.planner_subtask_source(planner, period_steps=0)


def test_subtask_source_with_a_factory_builds_one_planner_per_episode():
    made = []

    def factory(env):
        made.append(Planner("plug", f"task {env['id']}", OpenThenPick(), reader=CountingReader()))
        return made[-1]

    src = core.planner_subtask_source(factory)
    env_a, env_b = {"id": "a", "t": 0}, {"id": "b", "t": 0}
    assert src(env_a, None, 0) == "open the drawer" and src(env_a, None, 5) == "open the drawer"
    assert len(made) == 1 and src.planner is made[0] and made[0].state.tick == 1
    assert src(env_b, None, 0) == "open the drawer"  # t went back: a new episode
    assert len(made) == 2 and src.planner.task == "task b" and made[1].state.tick == 1
    with pytest.raises(TypeError, match="factory returned"):
        core.planner_subtask_source(lambda env: "not a planner")(env_a, None, 0)
    with unchecked(), pytest.raises(TypeError, match="Planner or a factory"):
        core.planner_subtask_source(42)


def test_core_imports_no_torch():
    import subprocess
    import sys

    code = "import sys, amc_jax.planner, amc_jax.planner.boundary_eval; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
