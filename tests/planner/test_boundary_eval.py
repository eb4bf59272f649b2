"""Boundary-level evaluation: success within five queries (not six), per-family rates, query observations,
JSON records, and the replay of a generated simulation dataset through the CLI (scripted and tiny-LM backends)."""

from __future__ import annotations

import json

import pytest

from amc_jax.planner import boundary_eval as be
from amc_jax.planner.core import Evidence
from amc_jax.planner.core import Memory
from amc_jax.planner.scripted import ScriptedPlanner
from amc_jax.sim import vocab


class CorrectAt:
    """Answers a wrong subtask until query k (1-based), then the correct one; counts its calls."""

    def __init__(self, family, correct, k):
        self.voc, self.correct, self.k, self.calls = vocab.vocabulary(family), correct, k, 0

    def propose(self, prompt, vocabulary, state, evidence):
        self.calls += 1
        wrong = next(u for u in self.voc if u != self.correct)
        return self.correct if self.calls >= self.k else wrong


def boundary(family, correct, prev=None, obs="nothing new", **meta):
    return be.Boundary(family, vocab.TASK_TEXT[family], obs, Memory(), prev, correct, meta)


@pytest.mark.parametrize("k", [1, 2, 5, 6, 9])
def test_success_within_five_queries(k):
    b = boundary("plug", "align the plug with the socket", "reorient the plug")
    backend = CorrectAt("plug", b.correct_next, k)
    r = be.evaluate_boundary(backend, b)
    assert r.success == (k <= 5)
    assert r.first_success == (k if k <= 5 else None)
    assert len(r.answers) == min(k, 5) and backend.calls == min(k, 5)  # stops at the first success


def test_per_family_rates_and_report():
    plug_next, vase_next = "pick up the plug", "wipe the vase"
    ks = {"plug": [1, 3, 6], "vase": [5, 7]}
    bs, backends = [], {}
    for fam, nxt in (("plug", plug_next), ("vase", vase_next)):
        for i, k in enumerate(ks[fam]):
            b = boundary(fam, nxt, idx=i)
            bs.append(b)
            backends[(fam, i)] = CorrectAt(fam, nxt, k)
    results = [be.evaluate_boundary(backends[(b.family, b.meta["idx"])], b) for b in bs]
    rep = be.make_report(results, 5)
    assert rep["families"]["plug"]["boundaries"] == 3 and rep["families"]["plug"]["successes"] == 2
    assert rep["families"]["plug"]["rate"] == pytest.approx(2 / 3)
    assert rep["families"]["plug"]["mean_queries_to_success"] == pytest.approx(2.0)
    assert rep["families"]["plug"]["first_query_rate"] == pytest.approx(1 / 3)
    assert rep["families"]["vase"]["rate"] == pytest.approx(1 / 2)
    assert rep["overall"] == {"boundaries": 5, "successes": 3, "rate": pytest.approx(3 / 5)}
    md = be.report_markdown(rep)
    assert "| plug | 3 | 2 | 66.7% | 33.3% | 2.00 | 0 |" in md and "| vase | 2 | 1 | 50.0% |" in md
    json.dumps(rep)  # JSON-able


def test_evaluate_with_backend_factory_and_rejections_are_counted():
    class Garbage:
        def __init__(self, family):
            pass

        def propose(self, *a):
            return "fly away"

    rep = be.evaluate([boundary("vase", "rotate the vase", "wipe the vase")], Garbage)
    assert rep["overall"]["successes"] == 0
    assert rep["families"]["vase"]["boundaries_with_rejected_or_failed_queries"] == 1
    assert rep["results"][0]["answers"] == ["wipe the vase"] * 5  # carried, never out of vocabulary


def test_query_q_sees_observation_q_and_the_boundary_state():
    seen = []

    class Spy:
        def propose(self, prompt, vocabulary, state, evidence):
            seen.append((evidence.objects["q"], state.prev_subtask, state.memory.events))
            return "rotate the vase"

    obs = [Evidence({"x": True}, {"q": q}) for q in range(3)]
    b = be.Boundary("vase", "g", obs, Memory(("done: stabilize the vase with the left arm",)), "wipe the vase",
                    "return the vase")  # fmt: skip
    r = be.evaluate_boundary(Spy(), b)
    assert not r.success and [s[0] for s in seen] == [0, 1, 2, 2, 2]  # the last observation repeats
    assert all(s[1] == "wipe the vase" and s[2] == b.memory.events for s in seen)  # never advanced


def test_boundary_validation_and_scripted_needs_evidence():
    with pytest.raises(ValueError, match="correct_next 'open the box'"):
        boundary("plug", "open the box")
    with pytest.raises(ValueError, match="prev_subtask"):
        boundary("plug", "open the drawer", prev="wipe the vase")
    with pytest.raises(TypeError, match="Evidence or text"):
        boundary("plug", "open the drawer", obs=[])
    with pytest.raises(ValueError, match="needs Evidence"):
        be.evaluate_boundary(ScriptedPlanner("plug"), boundary("plug", "open the drawer"))
    with pytest.raises(ValueError, match="max_queries"):
        be.evaluate_boundary(ScriptedPlanner("plug"), boundary("plug", "open the drawer"), 0)


def test_json_round_trip(tmp_path):
    bs = [
        be.Boundary(
            "plug",
            "g",
            [Evidence({"a": True}, {"n": 1}), "text obs"],
            Memory(("e",), {"k": "v"}),
            "open the drawer",
            "pick up the plug",
            {"episode": 3},
        ),  # fmt: skip
        boundary("vase", "wipe the vase"),
    ]
    be.save_boundaries(bs, tmp_path / "b.json")
    assert be.load_boundaries(tmp_path / "b.json") == bs
    (tmp_path / "bad.json").write_text(json.dumps([{"family": "plug"}]))
    with pytest.raises(ValueError, match="lacks"):
        be.load_boundaries(tmp_path / "bad.json")


# ---------------------------------------------------------------------------------------------------------
# A generated dataset, replayed


@pytest.fixture(scope="module")
def sim_dataset(tmp_path_factory):
    from amc_jax.sim.generate import generate
    from amc_jax.sim.generate import make_jobs

    out = tmp_path_factory.mktemp("planner_ds") / "ds"
    jobs = make_jobs(["plug", "vase"], {"plug": 1, "vase": 1}, {}, seed=0, image_size=(16, 16), render=False)
    generate(out, jobs, workers=1, progress_bar=False)
    return out


@pytest.mark.slow
@pytest.mark.torch
def test_boundaries_from_dataset_and_cli(sim_dataset, tmp_path, tiny_lm):
    bs = be.boundaries_from_dataset(sim_dataset, families=("plug", "vase"))
    plug = [b for b in bs if b.family == "plug"]
    vase = [b for b in bs if b.family == "vase"]
    assert [b.correct_next for b in plug] == list(vocab.PLUG_SUBTASKS[1:])
    assert [b.prev_subtask for b in plug] == list(vocab.PLUG_SUBTASKS[:-1])
    s_stab, s_rot, s_wipe, s_ret = vocab.VASE_SUBTASKS
    assert [b.correct_next for b in vase] == [s_wipe, s_rot, s_wipe, s_rot, s_ret]
    for b in plug:  # memory: every subtask left before U_{j-1}; U_{j-1} is "done" once the planner leaves it
        k = vocab.PLUG_SUBTASKS.index(b.correct_next)
        done = [e for e in b.memory.events if e.startswith("done: ")]
        assert done == [f"done: {s}" for s in vocab.PLUG_SUBTASKS[: k - 1]]
        assert len(b.observations) == 5 and all(isinstance(o, Evidence) for o in b.observations)
    assert "drawer opened" in plug[0].memory.events
    # the scripted planner names every recorded next subtask at the boundary frame itself
    rep = be.evaluate(bs, ScriptedPlanner)
    assert rep["overall"]["rate"] == 1.0 and all(r["first_success"] == 1 for r in rep["results"])
    # the CLI, scripted and with a tiny random LM from a local path
    assert be.main(["--dataset", str(sim_dataset), "--backend", "scripted", "--out", str(tmp_path / "s")]) == 0
    rep_s = json.loads((tmp_path / "s" / "boundary_report.json").read_text())
    assert rep_s["families"]["plug"]["rate"] == 1.0 and (tmp_path / "s" / "boundary_report.md").exists()
    model, tok = tiny_lm
    model.save_pretrained(tmp_path / "lm")
    tok.save_pretrained(tmp_path / "lm")
    args = ["--boundaries", str(tmp_path / "s" / "boundaries.json"), "--backend", "hf", "--model",
            str(tmp_path / "lm"), "--families", "plug", "--out", str(tmp_path / "h")]  # fmt: skip
    assert be.main(args) == 0
    rep_h = json.loads((tmp_path / "h" / "boundary_report.json").read_text())
    assert rep_h["overall"]["boundaries"] == 4 and 0.0 <= rep_h["overall"]["rate"] <= 1.0
    assert all(a in vocab.PLUG_SUBTASKS for r in rep_h["results"] for a in r["answers"])
    with pytest.raises(SystemExit, match="--model"):
        be.main(["--dataset", str(sim_dataset), "--backend", "hf"])


@pytest.mark.slow
def test_replay_modes_and_divergence_errors(sim_dataset, monkeypatch):
    from amc_jax.lerobot import LeRobotDataset

    by_expert = be.boundaries_from_dataset(sim_dataset, families=("plug",))
    by_actions = be.boundaries_from_dataset(sim_dataset, families=("plug",), replay="actions")
    assert [(b.prev_subtask, b.correct_next, b.meta) for b in by_actions] == [
        (b.prev_subtask, b.correct_next, b.meta) for b in by_expert
    ]
    with pytest.raises(ValueError, match="replay must be"):
        be.boundaries_from_dataset(sim_dataset, replay="video")
    column = LeRobotDataset.column

    def tampered(self, key):
        x = column(self, key).copy()
        if key == "action":
            x[20, :7] += 0.05  # a recorded action the expert never commanded
        return x

    monkeypatch.setattr(LeRobotDataset, "column", tampered)
    with pytest.raises(RuntimeError, match="episode 0 frame 20: the re-run expert"):
        be.boundaries_from_dataset(sim_dataset, families=("plug",))
    with pytest.raises(RuntimeError, match="replayed state differs"):
        be.boundaries_from_dataset(sim_dataset, families=("plug",), replay="actions")
