"""Closed-loop task progress in the built-in simulator (paper Table main; SPEC section 5).

Tasks: fruit familiar (train-split layouts at held-out seeds), fruit OOD (ood split), Plug (4 points), Vase
(5 points); `trials` per task (paper 50). One trial: reset the layout of (family, seed, split), then repeat
  horizon start   prompt = subtask_source(env, obs, t); `RTCRunner.start` (VLM once) on the current observation;
  RTC updates     execute 10 actions, `RTCRunner.update(10)` with the newest wrench, ... up to offset 40, then the
                  last 10 actions; then a new horizon,
until the task succeeds or `max_steps` is reached. The score is the final normalized progress (task points / max
points, physics-only scoring in `amc_jax.sim`); the table reports its mean per task in %.

Subtask sources: `expert_oracle` (the scripted expert's subtask schedule of the same layout, indexed by control
step), `task_state_oracle` (the scripted planner reading the live task state at 1 Hz), or any callable
(env, obs, t) -> subtask, e.g. `amc_jax.planner.planner_subtask_source(planner)`.

Outputs: closed_loop.md, closed_loop.json (per-trial progress), closed_loop.png (per-task bars).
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

from amc_jax.eval.policy import RTCRunner
from amc_jax.eval.policy import WrenchHistory

__all__ = [
    "TASKS",
    "ClosedLoopConfig",
    "EpisodeRunner",
    "expert_oracle",
    "run_closed_loop",
    "run_episode",
    "task_state_oracle",
]

# table column -> (family, split)
TASKS = {
    "fruit": ("fruit", "train"),
    "fruit_ood": ("fruit", "ood"),
    "plug": ("plug", "train"),
    "vase": ("vase", "train"),
}

SubtaskSource = Callable[[object, dict, int], str]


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

    def __post_init__(self):
        bad = [t for t in self.tasks if t not in TASKS]
        if bad:
            raise ValueError(f"unknown closed-loop tasks {bad}; known: {sorted(TASKS)}")
        if self.trials < 1:
            raise ValueError(f"trials must be >= 1, got {self.trials}")
        object.__setattr__(self, "tasks", tuple(self.tasks))
        object.__setattr__(self, "image_size", tuple(self.image_size))


def expert_oracle(family: str, seed: int, split: str) -> SubtaskSource:
    """The scripted expert's subtask at control step t for this layout (its own rollout, physics only, no images)."""
    from amc_jax.sim.env import SimEnv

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
    from amc_jax.planner import planner_subtask_source
    from amc_jax.planner.scripted import scripted_planner

    box: dict = {"env": None, "source": None}

    def source(env, obs, t: int) -> str:
        if box["env"] is not env:
            box["env"], box["source"] = env, planner_subtask_source(scripted_planner(env), period_steps=period_steps)
        return box["source"](env, obs, t)

    return source


def run_episode(runner: EpisodeRunner, env, subtask_source: SubtaskSource, rng, max_steps: int | None = None) -> dict:
    """One closed-loop trial from env's current reset state; returns progress, steps, success, the prompts used."""
    h = runner.policy.horizon
    offsets = runner.offsets
    limit = env.task.max_steps if max_steps is None else min(int(max_steps), env.task.max_steps)
    obs = env.observe()
    hist = runner.new_history()
    hist.append(obs)
    prompts, k, done = [], 0, False
    while not done:
        prompt = subtask_source(env, obs, env.steps)
        prompts.append(prompt)
        chunk = runner.start(obs, prompt, hist, noise=runner.policy.noise(jax.random.fold_in(rng, k), 1))
        k += 1
        bounds = list(offsets) + [h]
        for j in range(len(offsets)):
            if j > 0:
                chunk = runner.update(offsets[j], hist)
            for a in chunk[bounds[j] : bounds[j + 1]]:
                obs = env.step_action(a, render=False)
                hist.append(obs)
                done = env.task.success(env, env.layout) or env.steps >= limit
                if done:
                    break
            if done:
                break
        if not done:
            obs = env.observe()  # images for the next horizon's VLM pass
    return {"progress": env.normalized_progress(), "steps": int(env.steps),
            "success": bool(env.task.success(env, env.layout)), "prompts": prompts}  # fmt: skip


def run_closed_loop(
    policy,
    out_dir: str | os.PathLike,
    cfg: ClosedLoopConfig = ClosedLoopConfig(),
    subtask_source: SubtaskSource | None = None,
    *,
    subtask_factory: Callable[[str, int, str], SubtaskSource] = expert_oracle,
    runner: EpisodeRunner | None = None,
) -> dict:
    """All tasks x trials. subtask_source: one callable (env, obs, t) -> subtask shared by every trial (e.g. a
    planner source, which resets itself per episode); None: a fresh `subtask_factory(family, seed, split)` per trial
    (default: the expert oracle of that layout). runner: what drives the policy (default `RTCRunner(policy)`; a
    served checkpoint: `amc_jax.serve.client.RemoteRunner`, with policy None)."""
    from amc_jax.sim.env import SimEnv

    runner = RTCRunner(policy) if runner is None else runner
    results: dict[str, list[dict]] = {}
    for task in cfg.tasks:
        family, split = TASKS[task]
        results[task] = []
        for trial in range(cfg.trials):
            seed = cfg.seed_base + trial
            src = subtask_source if subtask_source is not None else subtask_factory(family, seed, split)
            rng = jax.random.fold_in(jax.random.fold_in(jax.random.key(cfg.noise_seed), cfg.tasks.index(task)), trial)
            with SimEnv.make(family, seed, split, image_size=cfg.image_size) as env:
                r = run_episode(runner, env, src, rng, cfg.max_steps)
            r.update(seed=seed, split=split)
            results[task].append(r)
    table = {t: 100.0 * float(np.mean([r["progress"] for r in rs])) for t, rs in results.items()}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["### Closed-loop mean normalized task progress (%)", "", "| Task | trials | progress |", "|---|---:|---:|"]
    lines += [f"| {t} | {len(results[t])} | {v:.1f} |" for t, v in table.items()]
    (out / "closed_loop.md").write_text("\n".join(lines) + "\n")
    (out / "closed_loop.json").write_text(json.dumps({"config": dataclasses.asdict(cfg), "table": table,
                                                      "trials": results}, indent=1))  # fmt: skip
    _plot(table, out / "closed_loop.png")
    return {"table": table, "trials": results}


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
