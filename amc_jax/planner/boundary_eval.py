"""Boundary-level planner evaluation (paper Sec. Experiments: 94.6% Vase, 92.4% Plug).

At N recorded subtask boundaries the planner starts from the boundary's state (global task G, memory, previous
subtask U_{j-1}) and is queried up to `max_queries` (5) times; the boundary is a success if the correct next
subtask appears among those answers. Query q sees observation q of the boundary (the last one repeats): with
`query_stride` > 0 these are the frames b, b + stride, ... (successive 1 Hz ticks, stride 30 at 30 Hz) clipped
to the new segment, each query still starting from the boundary's state; with stride 0 (or a single
observation) the same observation is re-queried, which only differs for a sampling backend (temperature > 0).

Boundaries come from a list of `Boundary` records (JSON: `save_boundaries` / `load_boundaries`) or from a
dataset written by `amc_jax.sim` (`boundaries_from_dataset`): each episode is replayed in the simulation from its
recorded seed and layout by re-running its scripted expert (actions, subtasks and states checked against the
recording; or by stepping the recorded actions, `replay="actions"`), the task-state
reader gives the evidence at each query frame, and the memory is the one the loop would hold at the boundary
(`core.update_memory` at 1 Hz ticks with the recorded subtasks, and once more on the segment's last frame).

    python -m amc_jax.planner.boundary_eval --dataset DIR --backend scripted|hf [--model PATH] [--out DIR]
        [--families plug,vase] [--max-queries 5] [--query-stride 30] [--temperature T] [--length-normalize]
    python -m amc_jax.planner.boundary_eval --boundaries FILE.json --backend hf --model PATH
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from amc_jax.conventions import STATE_DIM
from amc_jax.lerobot import LeRobotDataset
from amc_jax.lerobot import select_episodes
from amc_jax.planner.core import PLANNER_PERIOD_STEPS
from amc_jax.planner.core import Evidence
from amc_jax.planner.core import Memory
from amc_jax.planner.core import Planner
from amc_jax.planner.core import PlannerState
from amc_jax.planner.core import update_memory
from amc_jax.planner.hf import TransformersPlanner
from amc_jax.planner.scripted import ScriptedPlanner
from amc_jax.planner.scripted import make_reader
from amc_jax.sim import vocab
from amc_jax.sim.env import SimEnv
from amc_jax.sim.tasks.base import Layout

MAX_QUERIES = 5
REPLAY_STATE_TOL = 1e-3  # rad / gripper units: replayed vs recorded observation.state (float32 storage)
REPLAY_ACTION_TOL = 1e-5  # re-run expert's action vs the recorded float32 action


@dataclasses.dataclass(frozen=True)
class Boundary:
    """One recorded subtask boundary. observation: Evidence or text, or a list of them (one per query)."""

    family: str
    task: str
    observation: Any
    memory: Memory
    prev_subtask: str | None
    correct_next: str
    meta: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        voc = vocab.vocabulary(self.family)
        if self.correct_next not in voc:
            raise ValueError(f"Boundary.correct_next {self.correct_next!r} is not in the {self.family} vocabulary")
        if self.prev_subtask is not None and self.prev_subtask not in voc:
            raise ValueError(f"Boundary.prev_subtask {self.prev_subtask!r} is not in the {self.family} vocabulary")
        obs = list(self.observation) if isinstance(self.observation, (list, tuple)) else [self.observation]
        if not obs or not all(isinstance(o, (Evidence, str)) for o in obs):
            raise TypeError("Boundary.observation must be Evidence or text, or a non-empty list of them")
        object.__setattr__(self, "observation", tuple(obs))  # one form, so records compare equal after JSON

    @property
    def observations(self) -> list:
        return list(self.observation)


@dataclasses.dataclass(frozen=True)
class BoundaryResult:
    boundary: Boundary
    answers: tuple[str, ...]
    first_success: int | None  # 1-based query index of the first correct answer, None = failure
    problems: tuple[str, ...] = ()  # the planner's log: rejected / mapped proposals, backend exceptions

    @property
    def success(self) -> bool:
        return self.first_success is not None


def evaluate_boundary(backend: Any, b: Boundary, max_queries: int = MAX_QUERIES) -> BoundaryResult:
    """Query the planner up to max_queries times from the boundary's state; stop at the first correct answer."""
    if max_queries < 1:
        raise ValueError(f"max_queries must be >= 1, got {max_queries}")
    obs = b.observations
    if isinstance(backend, ScriptedPlanner) and any(isinstance(o, str) for o in obs):
        raise ValueError("the scripted backend needs Evidence observations, this boundary has text only")
    planner = Planner(b.family, b.task, backend, state=PlannerState(b.memory, b.prev_subtask, 0))
    answers = []
    for q in range(max_queries):
        out = planner.query(obs[min(q, len(obs) - 1)])
        answers.append(out.subtask)
        if out.subtask == b.correct_next:
            return BoundaryResult(b, tuple(answers), q + 1, _problems(planner))
    return BoundaryResult(b, tuple(answers), None, _problems(planner))


def _problems(planner: Planner) -> tuple[str, ...]:
    return tuple(f"{e.kind}: {e.detail}" for e in planner.log)


def evaluate(
    boundaries: Sequence[Boundary], backend: Any | Callable[[str], Any], max_queries: int = MAX_QUERIES
) -> dict:
    """Run every boundary; backend is one backend or a callable family -> backend. Returns the report dict."""
    if not boundaries:
        raise ValueError("no boundaries to evaluate")
    results = []
    for b in boundaries:
        factory = isinstance(backend, type) or not hasattr(backend, "propose")
        be = backend(b.family) if factory else backend
        results.append(evaluate_boundary(be, b, max_queries))
    return make_report(results, max_queries)


def make_report(results: Sequence[BoundaryResult], max_queries: int) -> dict:
    fams: dict[str, dict] = {}
    for r in results:
        f = fams.setdefault(
            r.boundary.family, {"n": 0, "success": 0, "queries_to_success": [], "by_next": {}, "problems": 0}
        )
        f["n"] += 1
        f["problems"] += int(any(not x.startswith("mapped") for x in r.problems))
        f["success"] += int(r.success)
        nxt = f["by_next"].setdefault(r.boundary.correct_next, [0, 0])
        nxt[0] += int(r.success)
        nxt[1] += 1
        if r.success:
            f["queries_to_success"].append(r.first_success)
    out_f = {}
    for fam, f in sorted(fams.items()):
        q = f["queries_to_success"]
        out_f[fam] = {
            "boundaries": f["n"],
            "successes": f["success"],
            "rate": f["success"] / f["n"],
            "mean_queries_to_success": float(np.mean(q)) if q else None,
            "first_query_rate": sum(1 for x in q if x == 1) / f["n"],
            "boundaries_with_rejected_or_failed_queries": f["problems"],
            "by_next_subtask": {k: {"successes": v[0], "boundaries": v[1]} for k, v in sorted(f["by_next"].items())},
        }
    n = len(results)
    return {
        "max_queries": max_queries,
        "families": out_f,
        "overall": {
            "boundaries": n,
            "successes": sum(r.success for r in results),
            "rate": sum(r.success for r in results) / n,
        },  # fmt: skip
        "results": [
            {
                "family": r.boundary.family,
                "correct_next": r.boundary.correct_next,
                "prev": r.boundary.prev_subtask,
                "answers": list(r.answers),
                "first_success": r.first_success,
                **r.boundary.meta,
            }  # fmt: skip
            for r in results
        ],
    }


def report_markdown(report: dict, title: str = "Boundary-level planner evaluation") -> str:
    k = report["max_queries"]
    lines = [f"### {title}", "", f"Success = correct next subtask within {k} queries.", ""]
    lines += ["| family | boundaries | success within k | rate | first-query rate | mean queries to success |"
              " rejected/failed |"]  # fmt: skip
    lines += ["|---|---|---|---|---|---|---|"]
    for fam, f in report["families"].items():
        mq = "-" if f["mean_queries_to_success"] is None else f"{f['mean_queries_to_success']:.2f}"
        lines.append(
            f"| {fam} | {f['boundaries']} | {f['successes']} | {100 * f['rate']:.1f}% | "
            f"{100 * f['first_query_rate']:.1f}% | {mq} | {f['boundaries_with_rejected_or_failed_queries']} |"
        )
    o = report["overall"]
    lines.append(f"| all | {o['boundaries']} | {o['successes']} | {100 * o['rate']:.1f}% | | | |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------------------
# Boundary records as JSON


def _ev_to_json(o):
    return {"events": dict(o.events), "objects": dict(o.objects)} if isinstance(o, Evidence) else o


def _ev_from_json(o):
    return Evidence(o["events"], o.get("objects", {})) if isinstance(o, dict) else o


def save_boundaries(boundaries: Sequence[Boundary], path: str | Path) -> None:
    rows = []
    for b in boundaries:
        obs = [_ev_to_json(o) for o in b.observations]
        rows.append({"family": b.family, "task": b.task, "observations": obs,
                     "memory": {"events": list(b.memory.events), "objects": dict(b.memory.objects)},
                     "prev_subtask": b.prev_subtask, "correct_next": b.correct_next, "meta": b.meta})  # fmt: skip
    Path(path).write_text(json.dumps(rows, indent=1) + "\n")


def load_boundaries(path: str | Path) -> list[Boundary]:
    rows = json.loads(Path(path).read_text())
    if not isinstance(rows, list):
        raise ValueError(f"{path}: expected a JSON list of boundary records")
    out = []
    for i, r in enumerate(rows):
        missing = [k for k in ("family", "task", "observations", "correct_next") if k not in r]
        if missing:
            raise ValueError(f"{path}: boundary record {i} lacks {missing}")
        mem = r.get("memory", {})
        out.append(
            Boundary(
                r["family"],
                r["task"],
                [_ev_from_json(o) for o in r["observations"]],
                Memory(tuple(mem.get("events", ())), mem.get("objects", {})),
                r.get("prev_subtask"),
                r["correct_next"],
                r.get("meta", {}),
            )  # fmt: skip
        )
    return out


# ---------------------------------------------------------------------------------------------------------
# Boundaries from a simulation dataset (replayed)


def boundaries_from_dataset(
    root: str | Path,
    *,
    families: Sequence[str] = ("plug", "vase"),
    max_queries: int = MAX_QUERIES,
    query_stride: int = PLANNER_PERIOD_STEPS,
    episodes: Sequence[int] | None = None,
    split: str | None = None,
    replay: str = "expert",
) -> list[Boundary]:
    """All subtask boundaries of the dataset's episodes of `families`, with evidence from a physics replay.

    replay "expert": re-run the episode's seeded scripted expert (checked action by action against the recording);
    "actions": step the recorded float32 actions (for episodes whose expert cannot be re-run; may drift in long
    contact phases, which the state check then reports)."""
    if replay not in ("expert", "actions"):
        raise ValueError(f"replay must be 'expert' or 'actions', got {replay!r}")
    ds = LeRobotDataset(root, image_keys=[])
    if "subtask_index" not in ds.features or not ds.subtasks:
        raise ValueError(f"{root}: the dataset has no subtask annotation (subtask_index + meta/subtasks.parquet)")
    sub_idx = ds.column("subtask_index")
    actions = ds.column("action")
    states = ds.column("observation.state")
    out: list[Boundary] = []
    for ep in select_episodes(ds, splits=None if split is None else (split,), episodes=episodes):
        meta = ds.episode_meta(ep)
        fam = meta.get("family")
        if fam is None or meta.get("layout") is None or meta.get("seed") is None:
            raise ValueError(
                f"{root}: episode {ep} has no family/seed/layout metadata (written by amc_jax.sim); for other "
                "datasets give boundary records with --boundaries"
            )
        if fam not in families:
            continue
        lo, hi = ds.episode_bounds(ep)
        labels = [ds.subtasks[int(i)] for i in sub_idx[lo:hi]]
        reader = make_reader(fam)
        layout = Layout.from_json(meta["layout"])
        with SimEnv.make(fam, int(meta["seed"]), layout.split, render=False) as env:
            if env.layout != layout:
                raise ValueError(f"{root}: episode {ep}: seed {meta['seed']} does not rebuild the recorded layout")
            task = env.task.task_text(env.layout)
            evid: dict[int, Evidence] = {}
            T = hi - lo
            # Re-run the seeded expert (float64 actions, as recorded) rather than the float32-stored actions:
            # in contact-rich segments the rounding grows to mm over a few hundred steps. Its actions, subtasks
            # and states are checked against the recording, so this is the recorded episode.
            expert = env.task.expert(env, env.layout, env.rng_expert) if replay == "expert" else None
            for t in range(T):
                err = float(np.abs(env.state16() - states[lo + t]).max())
                if err > REPLAY_STATE_TOL:
                    raise RuntimeError(
                        f"{root}: episode {ep} frame {t}: replayed state differs from the recording by {err:.2g}"
                        f" (replay={replay!r}; another robot model or MuJoCo version, or a non-deterministic expert?)"
                    )
                evid[t] = reader.read(env)
                if expert is None:
                    a16 = actions[lo + t][:STATE_DIM]
                else:
                    sub, a16 = next(expert)
                    a_err = float(np.abs(np.asarray(a16, np.float32) - actions[lo + t][:STATE_DIM]).max())
                    if sub != labels[t] or a_err > REPLAY_ACTION_TOL:
                        raise RuntimeError(
                            f"{root}: episode {ep} frame {t}: the re-run expert gives ({sub!r}, action off by "
                            f"{a_err:.2g}), the recording ({labels[t]!r}); try replay='actions'"
                        )
                env.step_action(a16, render=False)
        memory, prev = Memory(), None
        bounds = [t for t in range(1, T) if labels[t] != labels[t - 1]]
        last_b = 0
        for t in range(T):
            if t in bounds:
                ends = [x for x in bounds if x > t] + [T]
                stop = ends[0]
                frames = [t] if query_stride == 0 else [min(t + q * query_stride, stop - 1) for q in range(max_queries)]
                mem = update_memory(memory, prev, labels[t - 1], evid[t - 1])  # a tick on the segment's last frame
                out.append(
                    Boundary(
                        fam,
                        task,
                        [evid[f] for f in frames],
                        mem,
                        labels[t - 1],
                        labels[t],
                        {"episode": int(ep), "frame": int(t), "segment_frames": int(t - last_b)},
                    )  # fmt: skip
                )
                last_b = t
            if t % PLANNER_PERIOD_STEPS == 0:
                memory, prev = update_memory(memory, prev, labels[t], evid[t]), labels[t]
    return out


# ---------------------------------------------------------------------------------------------------------
# CLI


def make_backend(name: str, family: str, args) -> Any:
    if name == "scripted":
        return ScriptedPlanner(family)
    if name == "hf":
        if not args.model:
            raise SystemExit("--backend hf needs --model PATH (a local transformers causal-LM directory)")
        if "hf" not in args._cache:
            args._cache["hf"] = TransformersPlanner(
                args.model, length_normalize=args.length_normalize, temperature=args.temperature, seed=args.seed
            )
        return args._cache["hf"]
    raise SystemExit(f"unknown backend {name!r}; choose scripted or hf")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--dataset", help="LeRobot dataset written by amc_jax.sim (replayed for evidence)")
    src.add_argument("--boundaries", help="JSON list of boundary records (save_boundaries)")
    p.add_argument("--backend", choices=("scripted", "hf"), default="scripted")
    p.add_argument("--model", help="local transformers model directory for --backend hf")
    p.add_argument("--families", default="plug,vase")
    p.add_argument("--split", default=None, help="only episodes of this split (train / ood)")
    p.add_argument("--max-queries", type=int, default=MAX_QUERIES)
    p.add_argument("--query-stride", type=int, default=PLANNER_PERIOD_STEPS, help="frames between queries (0: same)")
    p.add_argument("--temperature", type=float, default=0.0)
    p.add_argument("--length-normalize", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="directory for boundary_report.{md,json} (and boundaries.json)")
    args = p.parse_args(argv)
    args._cache = {}
    fams = [f.strip() for f in args.families.split(",") if f.strip()]
    for f in fams:
        vocab.vocabulary(f)
    if args.dataset:
        bs = boundaries_from_dataset(
            args.dataset, families=fams, max_queries=args.max_queries, query_stride=args.query_stride,
            split=args.split,
        )  # fmt: skip
    else:
        bs = [b for b in load_boundaries(args.boundaries) if b.family in fams]
    if not bs:
        raise SystemExit(f"no subtask boundaries of families {fams} found")
    report = evaluate(bs, lambda fam: make_backend(args.backend, fam, args), args.max_queries)
    report["backend"] = args.backend
    report["model"] = args.model
    report["query_stride"] = args.query_stride
    md = report_markdown(report, f"Boundary-level planner evaluation ({args.backend})")
    sys.stdout.write(md)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "boundary_report.md").write_text(md)
        (out / "boundary_report.json").write_text(json.dumps(report, indent=1) + "\n")
        save_boundaries(bs, out / "boundaries.json")
    return 0


if __name__ == "__main__":
    from amc_jax import entry

    raise SystemExit(entry.run(main, prog="python -m amc_jax.planner.boundary_eval"))
