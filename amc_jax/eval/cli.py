"""`python -m amc_jax.eval --protocol steering|latent|force|closed_loop|imitation --checkpoint DIR --dataset DIR
--out DIR [--config zm.py:tiny] [--set key=value ...]` (the closed loop reads no dataset: --dataset is optional there; a
served checkpoint's closed loop: `python -m amc_jax.serve.sim_robot --server ws://HOST:PORT --out DIR`).

The checkpoint's assets give the training config (model variant, data conventions) and the norm stats; `--config`
replaces the stored config (checkpoints written without assets). `--set` overrides fields of `EvalConfig`
(e.g. `--set steering.num_clusters=20 --set closed_loop.trials=5 --set num_steps=5`).

Baselines: the stored config's `route` (`amc_jax.nn.routes`; old checkpoints saying none load as "plain") builds the
model and picks the sampler (`amc_jax.eval.policy.InferencePolicy`): "plain" the plain pi0.5 Euler sampler, or RSS's
guided sampler when the config has `guidance` (override with `--set guidance=G`; G = 1 is the plain conditional
sampler exactly); "forcevla" ForceVLA with its current-wrench token (zero in the steering protocol, the live wrench
in closed loop unless closed_loop_force=false). Steering and closed loop run on every route; latent and force need
z_M and the AMC force route and refuse baselines with a clear error.

Each protocol is one `Evaluator` in `EVALUATORS` (how it runs and writes its outputs, whether its force route is on,
whether it reads the dataset, whether it needs the AMC route); the parser's choices are its names.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from amc_jax import _env
from amc_jax.config import apply_overrides
from amc_jax.data import validate
from amc_jax.data.loader import make_source
from amc_jax.eval import closed_loop
from amc_jax.eval import force_ablation
from amc_jax.eval import imitation
from amc_jax.eval import latent
from amc_jax.eval import steering
from amc_jax.eval.budget import BudgetError
from amc_jax.eval.budget import checkpoint_budget
from amc_jax.eval.checkpoint import PolicyOptions
from amc_jax.eval.checkpoint import load_policy as checkpoint_policy
from amc_jax.eval.closed_loop import ClosedLoopConfig
from amc_jax.eval.imitation import ImitationConfig
from amc_jax.eval.steering import SteeringConfig
from amc_jax.kinematics import Robot
from amc_jax.training.checkpoints import load_assets
from amc_jax.training.codebook_record import initial_codebook

# The protocols and the checkpoint loader are called through their modules (`steering.run_on_dataset`,
# `checkpoints.load_params`), the names tests replace.
__all__ = ["EVALUATORS", "PROTOCOLS", "EvalConfig", "Evaluator", "Job", "load_policy", "main"]


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    steering: SteeringConfig = SteeringConfig()
    closed_loop: ClosedLoopConfig = ClosedLoopConfig()
    imitation: ImitationConfig = ImitationConfig()
    num_steps: int = 10  # Euler steps
    closed_loop_force: bool = True  # the force route on during closed loop (False: AMC without force)
    closed_loop_oracle: str = "task_state"  # "task_state" (scripted planner on the live state) | "expert" (schedule)
    latent_per_kind: int = 900  # per arm: up to this many single and as many dual samples (the paper's sets)
    latent_batch: int = 16
    mechanism_per_domain: int = 32  # z_M removal / shuffle samples per task domain (paper: 32)
    mechanism_domains: tuple[str, ...] = ("fruit", "plug", "vase")
    force_examples: int = 50
    force_families: tuple[str, ...] = ("plug", "vase")
    split: str = "heldout"  # latent and force: episodes training never read (amc_jax.sim.generate --heldout-episodes)
    seed: int = 0
    xla_opt_level: int | None = None  # e.g. 0 for fast CPU compiles of tiny models
    guidance: float | None = None  # RSS gamma; None: the checkpoint config's TrainConfig.guidance
    dtype: str | None = None  # compute dtype override of the model (None: the checkpoint's; float32: exact on CPU)


def load_policy(checkpoint: str, dataset: str | None, ecfg: EvalConfig, *, config_spec: str | None = None,
                use_force: bool = True):  # fmt: skip
    """(InferencePolicy, TrainConfig): `checkpoint.load_policy` with the sampling options of `ecfg`; `dataset`
    replaces the stored dataset path (None: keep it; closed loop reads no data). `use_force` is the protocol's."""
    opts = PolicyOptions(num_steps=ecfg.num_steps, use_force=use_force, guidance=ecfg.guidance, dtype=ecfg.dtype,
                         xla_opt_level=ecfg.xla_opt_level, config_spec=config_spec, dataset=dataset)  # fmt: skip
    return checkpoint_policy(checkpoint, opts)


def policy_meta(checkpoint: str, cfg, use_force: bool) -> dict:
    """What a records header says about the evaluated policy: checkpoint, config name / stage / route, whether the
    force route is on, and the training budget along its init_from chain (`amc_jax.eval.budget`)."""
    try:
        budget = checkpoint_budget(checkpoint)
    except BudgetError as e:
        budget = {"updates": None, "samples": None, "error": str(e)}
    return {"checkpoint": str(checkpoint), "name": getattr(cfg, "name", None), "stage": getattr(cfg, "stage", None),
            "route": getattr(cfg, "route", None), "use_force": bool(use_force), "budget": budget}  # fmt: skip


def dataset_robot(dataset: str | None, robot: str | None = None) -> Robot | None:
    """The robot FK of the protocols: `robot` ("builtin" or a spec file), else the spec file the dataset's label
    sidecar was written with (`python -m amc_jax.labels --robot SPEC`); None: the built-in robot."""
    if robot:
        return Robot.from_spec_arg(robot)
    meta_file = Path(dataset) / "amc_labels" / "meta.json" if dataset else None
    if meta_file is not None and meta_file.is_file():
        rec = json.loads(meta_file.read_text()).get("robot") or {}
        arg = rec.get("arg")
        if arg and arg != "builtin":
            if not Path(arg).is_file():
                raise FileNotFoundError(
                    f"{meta_file} was labeled with robot spec {arg!r}, which no longer exists: pass --robot SPEC"
                )
            return Robot.from_spec_arg(arg, model=rec.get("model"))
    return None


def validate_dataset(dataset: str | os.PathLike) -> None:
    """The open-time checks training applies (`amc_jax.data.validate`: finite, within the robot's joint limits), on
    every frame of the dataset an evaluation reads; raises DataError naming episode, frame, channel and value."""
    from amc_jax.lerobot import LeRobotDataset

    ds = LeRobotDataset(dataset)
    feats = ds.features or {}

    def col(key):
        return np.asarray(ds.column(key), np.float32) if key in feats else None

    states = col("observation.state")
    if states is None or states.ndim != 2:
        return  # another robot's layout: its source checks it when it opens
    actions = col("action")
    wrench = col("observation.wrench")
    validate.check_columns(ds, states=states, actions=actions if actions is not None and actions.ndim == 2 else None,
                           wrench=wrench)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Job:
    """What an evaluator is handed: the loaded policy and what the command line said."""

    protocol: str
    policy: object  # InferencePolicy
    cfg: object  # TrainConfig (the checkpoint's; vision on for the AMC-only protocols)
    checkpoint: str
    dataset: str | None
    out_dir: Path
    ecfg: EvalConfig
    config_spec: str | None
    robot: str | None  # see `dataset_robot`
    use_force: bool
    meta: dict  # the records header's policy description (`policy_meta`)


def _no_force(ecfg: EvalConfig) -> bool:
    return False


@dataclasses.dataclass(frozen=True)
class Evaluator:
    """One protocol of the CLI: `run(job)` evaluates and writes its outputs (records, tables, plots) under
    `job.out_dir`, returning (its result, the markdown report it wrote, which the CLI prints)."""

    run: Callable[[Job], tuple]
    use_force: Callable[[EvalConfig], bool] = _no_force  # the force route on during the protocol
    amc_only: bool = False  # reads z_M or the AMC force correction: baselines are refused
    needs_dataset: bool = True  # reads dataset frames: --dataset required and checked before the policy loads


def _steering(job: Job) -> tuple:
    own = dataset_robot(job.dataset, job.robot)  # None: the built-in robot, the protocol's default
    res = steering.run_on_dataset(job.policy, job.dataset, job.out_dir, job.ecfg.steering, meta=job.meta,
                                  **({} if own is None else {"robot": own}))  # fmt: skip
    return res, job.out_dir / "steering.md"


def _latent(job: Job) -> tuple:
    e = job.ecfg
    init = initial_codebook(load_assets(job.checkpoint)[1])
    res = latent.run_on_dataset(job.policy, job.cfg.data, job.out_dir, split=e.split, per_kind=e.latent_per_kind,
                                per_domain=e.mechanism_per_domain, domains=tuple(e.mechanism_domains),
                                batch_size=e.latent_batch, seed=e.seed, meta=job.meta, init_codebook=init)  # fmt: skip
    return res, job.out_dir / "latent.md"


def _force(job: Job) -> tuple:
    e = job.ecfg
    robot = dataset_robot(job.dataset, job.robot) or Robot.builtin()
    res = force_ablation.run_on_dataset(job.policy, robot, job.cfg.data, job.out_dir, split=e.split,
                                        num_examples=e.force_examples, seed=e.seed, meta=job.meta,
                                        families=tuple(e.force_families))  # fmt: skip
    return res, job.out_dir / "force_ablation.md"


def _imitation(job: Job) -> tuple:
    source = make_source(job.cfg.data, split="train")  # imitation is a fitting check: the frames trained on
    res = imitation.run_on_source(job.policy, source, cfg=job.ecfg.imitation)
    return res, imitation.write_outputs(res, job.out_dir, job.ecfg.imitation)


def _closed_loop(job: Job) -> tuple:
    factory = functools.partial(_closed_loop_policy, job.checkpoint, job.dataset, job.ecfg, job.config_spec,
                                job.use_force)  # fmt: skip
    res = closed_loop.run_closed_loop(job.policy, job.out_dir, job.ecfg.closed_loop,
                                      subtask_factory=closed_loop_subtask_factory(job.ecfg), meta=job.meta,
                                      dataset=job.dataset, policy_factory=factory)  # fmt: skip
    return res, job.out_dir / "closed_loop.md"


# A new protocol is one entry here (the parser's choices and the errors list these names).
EVALUATORS: dict[str, Evaluator] = {
    "steering": Evaluator(_steering),
    "latent": Evaluator(_latent, amc_only=True),
    "force": Evaluator(_force, use_force=lambda ecfg: True, amc_only=True),
    "closed_loop": Evaluator(_closed_loop, use_force=lambda ecfg: ecfg.closed_loop_force, needs_dataset=False),
    "imitation": Evaluator(_imitation),
}
PROTOCOLS = tuple(EVALUATORS)
AMC_ONLY = tuple(name for name, ev in EVALUATORS.items() if ev.amc_only)


def run(
    protocol: str,
    checkpoint: str,
    dataset: str | None,
    out: str,
    ecfg: EvalConfig,
    config_spec: str | None = None,
    robot: str | None = None,
):
    """Run one protocol of `EVALUATORS`; returns its result dict (`robot`: see `dataset_robot`)."""
    if protocol not in EVALUATORS:
        raise ValueError(f"unknown protocol {protocol!r}; choose from {PROTOCOLS}")
    ev = EVALUATORS[protocol]
    if dataset is not None and ev.needs_dataset:
        validate_dataset(dataset)  # a bad frame fails here in one line, not deep in a protocol (e.g. KMeans)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    use_force = ev.use_force(ecfg)
    policy, cfg = load_policy(checkpoint, dataset, ecfg, config_spec=config_spec, use_force=use_force)
    if ev.amc_only:
        policy.require_amc(f"protocol {protocol!r}")
        if not cfg.data.vision:  # a vision-free stage (z_T, B1) still holds the whole policy; these read images
            cfg = dataclasses.replace(cfg, data=cfg.data.replace(vision=True))
    meta = policy_meta(checkpoint, cfg, use_force)
    job = Job(protocol=protocol, policy=policy, cfg=cfg, checkpoint=checkpoint, dataset=dataset, out_dir=out_dir,
              ecfg=ecfg, config_spec=config_spec, robot=robot, use_force=use_force, meta=meta)  # fmt: skip
    res, md = ev.run(job)
    (out_dir / "eval_config.json").write_text(
        json.dumps(
            {
                "protocol": protocol,
                "checkpoint": str(checkpoint),
                "dataset": str(dataset),
                "eval": _jsonable(dataclasses.asdict(ecfg)),
            },
            indent=1,
        )  # fmt: skip
    )
    print(md.read_text())
    return res


def closed_loop_subtask_factory(ecfg: EvalConfig):
    """The closed loop's per-trial subtask source factory of `closed_loop_oracle` (picklable, for worker processes):
    the scripted planner on the live task state, or the expert schedule of each layout."""
    if ecfg.closed_loop_oracle not in ("task_state", "expert"):
        raise ValueError(f"closed_loop_oracle must be task_state|expert, got {ecfg.closed_loop_oracle!r}")
    return closed_loop.task_state_factory if ecfg.closed_loop_oracle == "task_state" else closed_loop.expert_oracle


def _closed_loop_policy(checkpoint, dataset, ecfg, config_spec, use_force):
    """The policy of one closed-loop worker process (module level: picklable)."""
    return load_policy(checkpoint, dataset, ecfg, config_spec=config_spec, use_force=use_force)[0]


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m amc_jax.eval", description=__doc__.splitlines()[0])
    p.add_argument("--protocol", required=True, choices=PROTOCOLS)
    p.add_argument("--checkpoint", required=True, help="stage work dir, its checkpoints/ dir, or one step dir")
    p.add_argument("--dataset", default=None,
                   help="LeRobot dataset root (amc_labels/ for steering/latent; closed loop reads none)")  # fmt: skip
    p.add_argument("--out", required=True, help="output directory (markdown, JSON, PNGs)")
    p.add_argument("--config", default=None, help="training config spec when the checkpoint has no config asset")
    p.add_argument("--robot", default=None,
                   help="'builtin' or a robot spec file (default: the dataset's label sidecar's)")  # fmt: skip
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="EvalConfig override, e.g. steering.num_clusters=20 (repeatable)")  # fmt: skip
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _env.enable_compilation_cache()
    if args.dataset is None and EVALUATORS[args.protocol].needs_dataset:
        parser.error(f"--dataset is required for protocol {args.protocol!r}")
    ecfg = apply_overrides(EvalConfig(), args.overrides)
    run(args.protocol, args.checkpoint, args.dataset, args.out, ecfg, config_spec=args.config, robot=args.robot)
    return 0


if __name__ == "__main__":  # pragma: no cover
    from amc_jax import entry

    entry.exit_on_startup_signals("python -m amc_jax.eval", when="before it finished")
    sys.exit(entry.run(main, prog="python -m amc_jax.eval"))
