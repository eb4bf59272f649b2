"""Closed-loop task progress in the built-in simulator (paper Table main; SPEC section 5).

Tasks: fruit familiar (train-split layouts at held-out seeds), fruit OOD (ood split), Plug (4 points), Vase
(5 points); `trials` per task (paper 50). Layouts (`ClosedLoopConfig.layouts`): "heldout" draws layout seeds
`seed_base + trial` that no demonstration used; "replay" takes the exact layouts (family, seed, split) of the first
`trials` episodes of the task's family and split in a dataset's episode table (`replay_layouts`): a policy that fits
its demonstrations must redo them there, so a replay that fails while the demonstrations succeed points at a
train / deploy skew or an underfit policy, not at generalization. One trial: reset the layout of (family, seed,
split), then repeat
  horizon start   prompt = subtask_source(env, obs, t); `RTCRunner.start` (VLM once) on the current observation;
  RTC updates     execute 10 actions, `RTCRunner.update(10)` with the newest wrench, ... up to offset 40, then the
                  last 10 actions; then a new horizon,
until the task succeeds or `max_steps` is reached. Scoring is physics-only (`amc_jax.sim.scoring`), on every control
step: a trial earns s of S points (paper: progress 100 s / S); Plug and Vase by milestones (a stage counts once it was
reached during the trial, even if lost later: the paper's "earns s_i of S"), fruit by its final state (a fruit
knocked back out of its box is not sorted). Both scores are kept per trial (`progress_milestone`,
`progress_final`); `progress` is the task's primary one (`PRIMARY`).

Table per task (`summarize`, from the per-trial records alone): trials, mean primary progress with a 95% Student-t
interval, the other score's mean, and the full-success rate with its 95% Wilson interval. Comparisons of two policies
on the same layouts (same seeds) are in `amc_jax.eval.report`.

Subtask sources: `expert_oracle` (the scripted expert's subtask schedule of the same layout, indexed by control
step), `task_state_oracle` (the scripted planner reading the live task state at 1 Hz), or any callable
(env, obs, t) -> subtask, e.g. `amc_jax.planner.planner_subtask_source(planner)`.

Trials run in `workers` processes (spawned; each builds the policy once from the checkpoint through a picklable
`policy_factory`) with a progress bar; a trial's record does not depend on the worker that ran it.

Outputs: closed_loop.md, closed_loop.json (table), records.jsonl.gz (one record per trial), closed_loop.png.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any
from typing import Protocol
from typing import runtime_checkable

import jax
import numpy as np

from amc_jax.eval import records as rec_lib
from amc_jax.eval import stats
from amc_jax.eval.budget import describe
from amc_jax.eval.policy import RTCRunner
from amc_jax.eval.policy import WrenchHistory
from amc_jax.planner import planner_subtask_source
from amc_jax.planner.scripted import scripted_planner
from amc_jax.sim.env import SimEnv
from amc_jax.sim.scoring import MilestoneTracker

__all__ = ["LAYOUTS", "PRIMARY", "TASKS", "ClosedLoopConfig", "EpisodeRunner", "TrialSpec", "expert_oracle",
           "replay_layouts", "run_closed_loop", "run_episode", "summarize", "task_state_factory", "task_state_oracle",
           "trial_specs"]  # fmt: skip

# table column -> (family, split)
TASKS = {
    "fruit": ("fruit", "train"),
    "fruit_ood": ("fruit", "ood"),
    "plug": ("plug", "train"),
    "vase": ("vase", "train"),
}

# the score a task's table reports first: milestones where stages can be lost (paper "earns s_i of S"), the final
# state for sorting (a fruit knocked back out was not sorted)
PRIMARY = {"fruit": "final", "fruit_ood": "final", "plug": "milestone", "vase": "milestone"}

SubtaskSource = Callable[[object, dict, int], str]
LAYOUTS = ("heldout", "replay")


@runtime_checkable
class EpisodeRunner(Protocol):
    """What drives the policy in an episode: `RTCRunner`, or a served checkpoint's `amc_jax.serve.client.RemoteRunner`
    (`.policy` gives the horizon and the noise draw, `.offsets` the RTC offsets)."""

    policy: Any
    offsets: tuple[int, ...]

    def new_history(self) -> WrenchHistory: ...

    def start(self, obs_dict: dict, prompt: str, history=None, *, noise=None, rng=None) -> np.ndarray: ...

    def update(self, offset: int, history=None) -> np.ndarray: ...


@dataclasses.dataclass(frozen=True)
class ClosedLoopConfig:
    tasks: tuple[str, ...] = ("fruit", "fruit_ood", "plug", "vase")
    trials: int = 50
    seed_base: int = 1_000_000  # held-out layout seeds: seed_base + trial (data generation uses small seeds)
    max_steps: int | None = None  # None: the task's own max_steps
    image_size: tuple[int, int] = (96, 96)
    noise_seed: int = 0
    layouts: str = "heldout"  # "heldout": seeds seed_base + trial | "replay": the dataset's recorded layouts
    # actions executed from each chunk before a new horizon (new VLM pass on the current observation); None: all H,
    # with the RTC suffix updates every 10 (the paper's force loop). A force-free policy's RTC updates regenerate the
    # same chunk (same z, noise and prefix), so without replanning it runs open loop for H steps.
    replan_steps: int | None = None
    workers: int = 1  # trial processes (> 1: spawned workers, each with its own policy)

    def __post_init__(self):
        bad = [t for t in self.tasks if t not in TASKS]
        if bad:
            raise ValueError(f"unknown closed-loop tasks {bad}; known: {sorted(TASKS)}")
        if self.trials < 1:
            raise ValueError(f"trials must be >= 1, got {self.trials}")
        if self.layouts not in LAYOUTS:
            raise ValueError(f"closed_loop.layouts must be one of {LAYOUTS}, got {self.layouts!r}")
        if self.workers < 1:
            raise ValueError(f"closed_loop.workers must be >= 1, got {self.workers}")
        if self.replan_steps is not None and self.replan_steps < 1:
            raise ValueError(
                f"closed_loop.replan_steps must be >= 1 (or None: the whole horizon), got {self.replan_steps}"
            )
        object.__setattr__(self, "tasks", tuple(self.tasks))
        object.__setattr__(self, "image_size", tuple(self.image_size))


def expert_oracle(family: str, seed: int, split: str) -> SubtaskSource:
    """The scripted expert's subtask at control step t for this layout (its own rollout, physics only, no images)."""
    with SimEnv.make(family, seed, split, render=False) as env:
        schedule = []
        for subtask, action in env.task.expert(env, env.layout, env.rng_expert):
            schedule.append(str(subtask))
            env.step_action(action, render=False)
            if env.steps >= env.task.max_steps:
                break
    if not schedule:
        raise RuntimeError(f"the {family} expert yielded no step for seed {seed}")

    def source(env, obs, t: int) -> str:
        return schedule[min(int(t), len(schedule) - 1)]

    source.schedule = schedule  # type: ignore[attr-defined]
    return source


def task_state_oracle(*, period_steps: int = 30) -> SubtaskSource:
    """The subtask read from the live task state: the scripted planner (`amc_jax.planner.scripted`) on the trial's
    env at 1 Hz; a fresh planner for every new env (one per trial)."""
    box: dict = {"env": None, "source": None}

    def source(env, obs, t: int) -> str:
        if box["env"] is not env:
            box["env"], box["source"] = env, planner_subtask_source(scripted_planner(env), period_steps=period_steps)
        return box["source"](env, obs, t)

    return source


def run_episode(runner: EpisodeRunner, env, subtask_source: SubtaskSource, rng, max_steps: int | None = None,
                primary: str = "final", replan_steps: int | None = None) -> dict:  # fmt: skip
    """One closed-loop trial from env's current reset state: final and milestone points (scored after every control
    step), steps, success, the prompts used; `progress` is the `primary` score ("final" | "milestone").

    replan_steps: actions executed from each chunk before the next horizon starts on a new observation (None: the
    whole horizon H, with the RTC updates at the runner's offsets; k < H: the updates at offsets below k, then a new
    VLM pass on the current images and state)."""
    if primary not in ("final", "milestone"):
        raise ValueError(f"primary score must be 'final' or 'milestone', got {primary!r}")
    h = runner.policy.horizon
    run = h if replan_steps is None else int(replan_steps)
    if not 1 <= run <= h:
        raise ValueError(f"replan_steps must be in [1, {h}], got {replan_steps}")
    offsets = tuple(o for o in runner.offsets if o < run)
    limit = env.task.max_steps if max_steps is None else min(int(max_steps), env.task.max_steps)
    tracker = MilestoneTracker(env.task.family)
    tracker.update(env.model, env.data, env.layout)
    obs = env.observe()
    hist = runner.new_history()
    hist.append(obs)
    prompts, k, done = [], 0, False
    while not done:
        prompt = subtask_source(env, obs, env.steps)
        prompts.append(prompt)
        chunk = runner.start(obs, prompt, hist, noise=runner.policy.noise(jax.random.fold_in(rng, k), 1))
        k += 1
        bounds = list(offsets) + [run]
        for j in range(len(offsets)):
            if j > 0:
                chunk = runner.update(offsets[j], hist)
            for a in chunk[bounds[j] : bounds[j + 1]]:
                obs = env.step_action(a, render=False)
                tracker.update(env.model, env.data, env.layout)
                hist.append(obs)
                done = env.task.success(env, env.layout) or env.steps >= limit
                if done:
                    break
            if done:
                break
        if not done:
            obs = env.observe()  # images for the next horizon's VLM pass
    s_max = float(env.task.max_points)
    final = env.normalized_progress()
    out = {"points_final": tracker.final, "points_milestone": tracker.points, "max_points": s_max,
           "milestones": tracker.components, "progress_final": final,
           "progress_milestone": tracker.points / s_max, "steps": int(env.steps),
           "success": bool(env.task.success(env, env.layout)), "prompts": prompts}  # fmt: skip
    out["progress"] = out[f"progress_{primary}"]
    return out


@dataclasses.dataclass(frozen=True)
class TrialSpec:
    """One trial: a task column, its trial number and the layout (family, seed, split) it resets to."""

    task: str
    trial: int
    family: str
    seed: int
    split: str
    episode_index: int | None = None  # replay: the recorded episode whose layout this is


def replay_layouts(dataset, family: str, split: str, n: int) -> list[tuple[int, int]]:
    """(episode index, layout seed) of n trials on the recorded layouts of `family` and `split`, in a dataset's
    episode table order (`amc_jax.lerobot.select_episodes`, the training pipeline's own selection).

    A layout recorded more than once (DART copies share their clean episode's seed, `sim.generate`) counts once, at
    its first episode; with fewer distinct layouts than n, trials cycle through them (each trial draws its own
    policy noise, so a repeated layout is a new trial of the same scene)."""
    from amc_jax.lerobot import LeRobotDataset
    from amc_jax.lerobot import select_episodes

    ds = dataset if hasattr(dataset, "episode_meta") else LeRobotDataset(dataset)
    layouts, seen = [], set()
    for ep in select_episodes(ds, splits=(split,), families=(family,)):
        meta = ds.episode_meta(ep)
        if "seed" not in meta:
            raise KeyError(f"episode {ep} meta has no 'seed': its layout cannot be replayed")
        if int(meta["seed"]) not in seen:
            seen.add(int(meta["seed"]))
            layouts.append((int(ep), int(meta["seed"])))
    if not layouts:
        raise ValueError(
            f"closed_loop.layouts=replay needs recorded {family!r} episodes of split {split!r}; "
            f"{getattr(ds, 'root', 'the dataset')} has none"
        )
    return [layouts[t % len(layouts)] for t in range(n)]


def trial_specs(cfg: ClosedLoopConfig, dataset=None) -> list[TrialSpec]:
    """Every trial of `cfg`, in table order (task, then trial)."""
    specs = []
    for task in cfg.tasks:
        family, split = TASKS[task]
        if cfg.layouts == "replay":
            if dataset is None:
                raise ValueError("closed_loop.layouts=replay reads the recorded layouts: pass --dataset")
            layouts = replay_layouts(dataset, family, split, cfg.trials)
        else:
            layouts = [(None, cfg.seed_base + t) for t in range(cfg.trials)]
        specs += [TrialSpec(task, t, family, seed, split, ep) for t, (ep, seed) in enumerate(layouts)]
    return specs


def _run_trial(runner: EpisodeRunner, spec: TrialSpec, cfg: ClosedLoopConfig, src: SubtaskSource) -> dict:
    # the noise of a trial depends on (task, trial) only, so a trial's record is the same in any worker
    rng = jax.random.fold_in(jax.random.fold_in(jax.random.key(cfg.noise_seed), cfg.tasks.index(spec.task)),
                             spec.trial)  # fmt: skip
    with SimEnv.make(spec.family, spec.seed, spec.split, image_size=cfg.image_size) as env:
        r = run_episode(runner, env, src, rng, cfg.max_steps, primary=PRIMARY[spec.task], replan_steps=cfg.replan_steps)
    rec = {"task": spec.task, "trial": spec.trial, "family": spec.family, "seed": spec.seed, "split": spec.split,
           "primary": PRIMARY[spec.task], "layouts": cfg.layouts, **r}  # fmt: skip
    if spec.episode_index is not None:
        rec["episode_index"] = spec.episode_index
    return rec


_WORKER: dict = {}


def _worker_init(policy_factory: Callable[[], Any]) -> None:
    _WORKER["runner"] = RTCRunner(policy_factory())


def _worker_trial(job) -> dict:
    spec, cfg, subtask_factory = job
    return _run_trial(_WORKER["runner"], spec, cfg, subtask_factory(spec.family, spec.seed, spec.split))


def run_closed_loop(
    policy,
    out_dir: str | os.PathLike,
    cfg: ClosedLoopConfig = ClosedLoopConfig(),
    subtask_source: SubtaskSource | None = None,
    *,
    subtask_factory: Callable[[str, int, str], SubtaskSource] = expert_oracle,
    meta: dict | None = None,
    runner: EpisodeRunner | None = None,
    dataset=None,
    policy_factory: Callable[[], Any] | None = None,
    progress: bool = True,
) -> dict:
    """All tasks x trials. subtask_source: one callable (env, obs, t) -> subtask shared by every trial (e.g. a
    planner source, which resets itself per episode); None: a fresh `subtask_factory(family, seed, split)` per trial
    (default: the expert oracle of that layout). meta: the policy's description for the records header (checkpoint,
    route, training budget; `amc_jax.eval.cli` fills it). runner: what drives the policy (default `RTCRunner(policy)`;
    a served checkpoint: `amc_jax.serve.client.RemoteRunner`, with policy None). dataset: the recorded episodes of
    `layouts="replay"` (a path or a `LeRobotDataset`). policy_factory: a picklable zero-argument callable building the
    policy in each worker process (`cfg.workers > 1`; `subtask_factory` must then be picklable too)."""
    specs = trial_specs(cfg, dataset)
    bar = _progress(len(specs), progress)
    trials: list[dict] = []
    if cfg.workers > 1:
        if policy_factory is None or subtask_source is not None:
            raise ValueError("closed_loop.workers > 1 needs a policy_factory and a per-trial subtask_factory")
        import concurrent.futures as cf
        import multiprocessing as mp

        jobs = [(s, cfg, subtask_factory) for s in specs]
        with cf.ProcessPoolExecutor(min(cfg.workers, len(specs)), mp_context=mp.get_context("spawn"),
                                    initializer=_worker_init, initargs=(policy_factory,)) as pool:  # fmt: skip
            futures = [pool.submit(_worker_trial, j) for j in jobs]
            for fut in cf.as_completed(futures):
                trials.append(fut.result())
                bar.update(1)
        order = {(s.task, s.trial): i for i, s in enumerate(specs)}
        trials.sort(key=lambda r: order[(r["task"], r["trial"])])
    else:
        runner = RTCRunner(policy) if runner is None else runner
        for spec in specs:
            src = subtask_source if subtask_source is not None else subtask_factory(spec.family, spec.seed, spec.split)
            trials.append(_run_trial(runner, spec, cfg, src))
            bar.update(1)
    bar.close()
    header = {"config": dataclasses.asdict(cfg), "policy": dict(meta or {})}
    return write_outputs(header, trials, out_dir)


def _progress(total: int, on: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="closed-loop trials", unit="trial", disable=not on, dynamic_ncols=True)


def task_state_factory(family: str, seed: int, split: str) -> SubtaskSource:
    """A picklable per-trial factory of `task_state_oracle` (the scripted planner on the trial's own env)."""
    return task_state_oracle()


def summarize(trials: list[dict]) -> list[dict]:
    """Per task (in first-seen order): n trials, the primary score's mean progress (%) with its 95% t interval, both
    scores' means, and the full-success rate (%) with its 95% Wilson interval."""
    rows = []
    for task in dict.fromkeys(r["task"] for r in trials):
        rs = [r for r in trials if r["task"] == task]
        prim = rs[0]["primary"]
        if any(r["primary"] != prim for r in rs):
            raise ValueError(f"task {task!r} mixes primary scores {sorted({r['primary'] for r in rs})}")
        p = np.array([r[f"progress_{prim}"] for r in rs], np.float64)
        k = sum(bool(r["success"]) for r in rs)
        lo, hi = stats.t_interval(p)
        wl, wh = stats.wilson_interval(k, len(rs))
        rows.append({"task": task, "n": len(rs), "primary": prim, "progress": 100.0 * float(p.mean()),
                     "progress_ci": [100.0 * max(lo, 0.0), 100.0 * min(hi, 1.0)] if len(rs) > 1 else None,
                     "progress_final": 100.0 * float(np.mean([r["progress_final"] for r in rs])),
                     "progress_milestone": 100.0 * float(np.mean([r["progress_milestone"] for r in rs])),
                     "success": 100.0 * k / len(rs), "success_ci": [100.0 * wl, 100.0 * wh]})  # fmt: skip
    return rows


def _ci(c) -> str:
    return "-" if c is None else f"[{c[0]:.1f}, {c[1]:.1f}]"


def markdown(rows: list[dict], policy: dict | None = None) -> str:
    lines = ["### Closed-loop mean normalized task progress (%)", "",
             "| Task | trials | scored by | progress | 95% CI | final-state | milestones | success | 95% CI |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['task']} | {r['n']} | {r['primary']} | {r['progress']:.1f} | {_ci(r['progress_ci'])} | "
                     f"{r['progress_final']:.1f} | {r['progress_milestone']:.1f} | {r['success']:.1f} | "
                     f"{_ci(r['success_ci'])} |")  # fmt: skip
    lines += ["", "progress: the task's primary score (milestones for Plug / Vase, final state for fruit); 95% CI: "
              "Student t over trials (progress), Wilson (success)."]  # fmt: skip
    if policy:
        lines.append(f"Training budget (updates / samples): {describe(policy.get('budget'))}.")
    return "\n".join(lines) + "\n"


def write_outputs(header: dict, trials: list[dict], out_dir: str | os.PathLike) -> dict:
    """records.jsonl.gz, then closed_loop.md / .json / .png rebuilt from those records alone."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rec_lib.write_records(out, "closed_loop", header, trials)
    header, trials = rec_lib.read_records(out, "closed_loop")
    rows = summarize(trials)
    table = {r["task"]: r["progress"] for r in rows}
    (out / "closed_loop.md").write_text(markdown(rows, header.get("policy")))
    (out / "closed_loop.json").write_text(json.dumps({"config": header["config"], "policy": header.get("policy"),
                                                      "table": table, "summary": rows}, indent=1))  # fmt: skip
    _plot(table, out / "closed_loop.png")
    by_task = {t: [r for r in trials if r["task"] == t] for t in table}
    return {"table": table, "summary": rows, "trials": by_task}


def _plot(table: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.bar(list(table), list(table.values()), color="tab:blue")
    ax.set_ylim(0, 100)
    ax.set_ylabel("mean normalized progress (%)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
