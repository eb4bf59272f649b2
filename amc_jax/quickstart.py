"""The whole recipe on a laptop: `python -m amc_jax.quickstart [--workdir runs/quickstart] [--no-eval]`.

Knobs for a larger run of the same pipeline (a GPU, or a longer CPU run): `--steps N` (updates per stage),
`--atomic-episodes N` (training atomic episodes; default 72), `--task-episodes N` (training episodes per task family;
default 6), `--heldout-task-episodes N` (held-out episodes per task family for the grounding lines; default 1) and
`--set [STAGE.]key=value` (a stage-config override, `zt.batch_size=32`, `zm.peak_lr=1e-3`; without a stage prefix it
applies to all four stages; unknown keys are refused before any work). `--variant small` trains the small model
(112-pixel images; the small tier's stage configs) on a GPU, `--last-stage zm` stops after z_M (all the grounding and
steering lines need), `--image-mode png` stores a generated dataset's cameras as PNG frames (no PyAV to read them),
`--allow-config-change` resumes stages trained under another config or dataset (re-scoring a finished run).

1. generates the built-in simulation dataset (`amc_jax.sim.generate.quickstart_dataset`) into WORKDIR/data,
2. writes its FK atomic labels (`amc_jax.labels`) and quantile norm stats (train split),
3. trains z_T -> z_M -> B1 -> B2 with the tiny model (about 3,400 updates in all: z_T's 800, `ZT_DEFAULTS`, z_M's
   2400 with an EMA of the parameters, `ZM_DEFAULTS`; each stage starts from the
   previous stage's params), in WORKDIR/{zt,zm,b1,b2}, and prints each stage's objective on one fixed batch
   (training episodes, no augmentation, fixed flow noise and time) before and after the stage, so that a falling
   loss is visible through the batch-to-batch noise of the logged losses (batch 8-32),
4. with `--eval` (default on): after z_M the imitation line (`amc_jax.eval.imitation`: TCP step predicted vs
   demonstrated, TCP RMS, chunk-to-noise correlation) and the closed-loop line (fruit, force route off: the recorded
   layout of one training episode and two held-out layout seeds, progress per trial), after training the grounding
   diagnostic on the held-out split (`amc_jax.eval.grounding`: nearest-code accuracy of z_T's and z_M's directions on
   single-atom rows, hold apart, against updates, drawn to WORKDIR/grounding_curves.png), and at the end the atomic
   steering table via `amc_jax.eval.steering.run_quick`, then the same interventions with the oracle coordinate (the
   requested mode's code as the prompted arm's z: execution without grounding); it prints where the checkpoints and
   plots are.

Every step is skipped when its output already exists, so an interrupted quickstart continues where it stopped
(a stage itself resumes from its last checkpoint).
"""

from __future__ import annotations

if __name__ == "__main__":  # first of all: a SIGTERM during the imports below already ends with rc 75 and one line
    from amc_jax import entry as _entry

    _entry.exit_on_startup_signals("python -m amc_jax.quickstart")

import argparse
import sys
import time
from pathlib import Path

import amc_jax._env  # noqa: F401  (the CPU XLA flag must be set before jax is first imported, below)
from amc_jax import _env

# isort: split
import jax

from amc_jax.config import ConfigError
from amc_jax.config import load_config
from amc_jax.conventions import STAGES
from amc_jax.data import NormStats
from amc_jax.data import compute_norm_stats
from amc_jax.data import make_dataset
from amc_jax.data.loader import _default_tokenizer
from amc_jax.data.loader import make_source
from amc_jax.data.norm import STATS_FILENAME
from amc_jax.eval import grounding
from amc_jax.eval import imitation
from amc_jax.eval.latent import codebooks
from amc_jax.eval.policy import InferencePolicy
from amc_jax.labels.cli import main as labels_main
from amc_jax.lerobot import LeRobotDataset
from amc_jax.lerobot import episode_family
from amc_jax.lerobot import select_episodes
from amc_jax.nn.routes import build_model
from amc_jax.sim.generate import QUICKSTART
from amc_jax.sim.generate import quickstart_dataset
from amc_jax.train import train
from amc_jax.training import losses
from amc_jax.training.checkpoints import load_params
from amc_jax.training.metrics import read_jsonl
from amc_jax.training.model_view import LinenPolicy

# The quickstart's z_M on top of the tiny config (800 updates, no EMA): one compiled step for every phase (issue 28)
# halved the run, and the time it freed buys 2400 updates with an EMA of 0.99 (openpi's default), measured on the
# default dataset and z_T (2026-12-24, one seed): pair separation 73.1% -> 92.3% of 26, single Vs. Empty 51.9% vs
# the Empty endpoint's 45.4% (p 0.14) -> 53.7% vs 33.3% (p 5e-7), TCP step 8.0x -> 3.9x, held-out d_M right 79% ->
# 84%, left 57% -> 45% (README "The quickstart's numbers"; 2026-12-17, 2400 updates at teacher weight 0.05: 76.9%,
# p 5e-4, 3.6x). `--set zm.num_steps=800 --set zm.ema_decay=null` restores the tiny config's.
ZM_DEFAULTS = ("num_steps=2400", "ema_decay=0.99")
# The quickstart's z_T: 800 updates (the tiny config keeps 300). In its first 100 updates the codes drift together
# and then spread; 300 stop mid-recovery (separation 89.8 -> 83.9 deg, opposite pairs 52-64 deg), 600 carry it past
# the draw (91.9 / 91.9 deg on seed 0: short of issue 27's 92), 800 past 92 on three seeds (93.2-94.4 deg), and with
# the same z_M recipe on the same data, paired by seed against 600: held-out d_M right / left 84 / 83% vs 83 / 70%
# (seed 0), 86 / 87% vs 75 / 84% (seed 1), 86 / 81% vs 86 / 85% (seed 2); steering pooled over the seeds unchanged
# (single Vs. Empty 50 better / 42 worse, p 0.47) (experiments/grounding, "z_T of 800 updates"; 2026-12-25). It costs
# 50-70 s on an idle 2-core CPU. `--set zt.num_steps=600` restores the previous quickstart, 300 the tiny config.
ZT_DEFAULTS = ("num_steps=800",)
STAGE_DEFAULTS = {"zt": ZT_DEFAULTS, "zm": ZM_DEFAULTS}
# `--variant small` (a GPU: 112-pixel images, ~80M parameters) keeps the small tier's stage configs (3,000 z_T and
# z_M updates at batch 32, configs/common.py) and takes only the quickstart's z_M EMA: the counts above are tuned to
# the tiny model's 15 CPU minutes, not to the small one.
VARIANT_STAGE_DEFAULTS = {"tiny": STAGE_DEFAULTS, "small": {"zm": ("ema_decay=0.99",)}}
VARIANTS = tuple(VARIANT_STAGE_DEFAULTS)
EVAL_BATCH = 16  # examples in the fixed evaluation batch
EVAL_SEED = 1234  # its shuffle and its flow noise / time
FAST = {"xla_backend_optimization_level": 0}


def _compiler_options(cfg) -> dict | None:
    """Fast-compiling XLA for the tiny model on a CPU (seconds per program); the small one runs compiled as usual."""
    return FAST if cfg.model_variant == "tiny" else None


def _dataset(data_dir: Path, regenerate: bool, atomic_episodes: int | None = None, workers: int = 2,
             task_episodes: int | None = None, heldout_task_episodes: int | None = None,
             image_mode: str = "video") -> None:  # fmt: skip
    if (data_dir / "meta" / "info.json").exists() and not regenerate:
        print(f"[quickstart] dataset exists: {data_dir}")
        return

    t0 = time.time()
    quickstart_dataset(data_dir, overwrite=True, atomic_episodes=atomic_episodes, workers=workers,
                       task_episodes=task_episodes, heldout_task_episodes=heldout_task_episodes,
                       image_mode=image_mode)  # fmt: skip
    print(f"[quickstart] generated the simulation dataset in {time.time() - t0:.0f} s: {data_dir}")


def _labels(data_dir: Path) -> None:
    if (data_dir / "amc_labels").is_dir():
        print(f"[quickstart] labels exist: {data_dir / 'amc_labels'}")
        return

    t0 = time.time()
    if labels_main(["--dataset", str(data_dir), "--no-progress"]) != 0:
        raise RuntimeError(f"labeling {data_dir} failed (see the message above)")
    print(f"[quickstart] FK labels in {time.time() - t0:.0f} s")


def _norm_stats(data_dir: Path) -> Path:
    out = data_dir / STATS_FILENAME
    if out.exists():
        print(f"[quickstart] norm stats exist: {out}")
        return out
    stats = compute_norm_stats(LeRobotDataset(str(data_dir)), splits=("train",), progress=False)
    stats.save(out)
    print(f"[quickstart] norm stats: {out}")
    return out


def split_sets(sets: list[str]) -> dict[str, list[str]]:
    """`[STAGE.]key=value` overrides -> {stage: ["key=value", ...]}; an unprefixed one goes to every stage."""
    out: dict[str, list[str]] = {s: [] for s in STAGES}
    for item in sets:
        key, eq, _ = item.partition("=")
        if not eq or not key:
            raise ConfigError(f"--set {item!r}: expected [STAGE.]key=value")
        head, dot, rest = item.partition(".")
        if dot and head in STAGES:
            out[head].append(rest)
        else:
            for s in STAGES:
                out[s].append(item)
    return out


def _stage_config(stage: str, data_dir: Path, prev: Path | None, steps: int | None, sets: dict | None = None,
                  variant: str = "tiny"):  # fmt: skip
    """The quickstart's stage config of `variant` (tiny by default); `sets`: `split_sets` of the --set overrides."""
    arg = f"{variant},dataset={data_dir}" + (f",steps={steps}" if steps else "")
    own = list(VARIANT_STAGE_DEFAULTS[variant].get(stage, ()))  # before the user's --set, which may override them
    if steps:
        own = [o for o in own if not o.startswith("num_steps=")]
    overrides = ["progress=true", *own, *(sets or {}).get(stage, [])]
    if prev is not None:
        overrides.append(f"init_from={prev}")
    if stage == "zm":
        # One compile for both final phases: continuation and stabilization start together.
        overrides += ["cf_from_frac=0.8", "stabilize_from_frac=0.8"]
    return load_config(f"{stage}.py:{arg}", overrides)


def _start_params(cfg, prev: Path | None):
    """The params a stage starts from: the previous stage's checkpoint, else the loop's random init (same rng)."""
    if prev is not None:
        return load_params(prev)[0]
    _, init_params, _ = build_model(cfg)
    init_rng, _ = jax.random.split(jax.random.key(cfg.seed))  # as amc_jax.training.loop.run_stage
    return jax.jit(init_params, compiler_options=_compiler_options(cfg))(init_rng)


def _fixed_batch_losses(cfg, params_list) -> list[float]:
    """The stage objective (z_M: its base phase) of each params tree on one fixed batch with fixed noise and time."""
    model, _, _ = build_model(cfg)
    policy = LinenPolicy(model)
    batch = next(iter(make_dataset(cfg.data, split="train", seed=EVAL_SEED, global_batch=EVAL_BATCH, train=False)))
    rng = jax.random.key(EVAL_SEED)
    fn = jax.jit(
        lambda p, b: losses.stage_loss(policy, p, b, rng, cfg.loss)[0], compiler_options=_compiler_options(cfg)
    )
    return [float(fn(p, batch)) for p in params_list]


def _codebook_line(init_params, params) -> str | None:
    """Separation of each arm's codebook after the stage beside the one at z_T's random init, and the codes' largest
    cosine to their initial values (a codebook at cosine ~1 with its draw was not learned)."""
    from amc_jax.atoms import ARMS
    from amc_jax.eval.metrics import codebook_change
    from amc_jax.training.codebook_record import codebook_of

    a, b = codebook_of(init_params), codebook_of(params)
    if a is None or b is None:
        return None
    parts = []
    for k, arm in enumerate(ARMS):
        ch = codebook_change(a[k], b[k])
        parts.append(
            f"{arm} {ch['separation_init_deg']:.1f} -> {ch['separation_deg']:.1f} deg "
            f"(code cos to init max {ch['cos_to_init_max']:.3f}, mean {ch['cos_to_init_mean']:.3f})"
        )
    return "codebook separation at init -> now: " + "; ".join(parts)


def _logged_losses(workdir: Path) -> tuple[float, float] | None:
    """First and last logged (single-batch) training loss of a stage, from its metrics.jsonl."""
    path = workdir / "metrics.jsonl"
    recs = [r for r in read_jsonl(path) if "loss" in r] if path.exists() else []
    return (recs[0]["loss"], recs[-1]["loss"]) if recs else None


def _inference_policy(cfg, params, use_force: bool = True) -> InferencePolicy:
    """The InferencePolicy of a stage config and its params (fast-compiling on CPU), with the config's data
    conventions (action mode, state width, wrench channels: `eval.checkpoint.inference_config`, as every loader)."""
    from amc_jax.eval.checkpoint import inference_config

    model, _, _ = build_model(cfg)
    tokenizer = _default_tokenizer(cfg.data)()
    stats = NormStats.load(cfg.data.norm_stats_path)
    icfg = inference_config(cfg, stats, use_force=use_force)
    return InferencePolicy(model, params, stats, tokenizer, icfg, compiler_options=_compiler_options(cfg))


def _imitation(cfg, params) -> dict:
    """The imitation check (`amc_jax.eval.imitation`) of a z_M policy on training frames; prints one line."""
    t0 = time.time()
    res = imitation.run_on_source(_inference_policy(cfg, params), make_source(cfg.data, split="train"))
    print(f"[quickstart] {imitation.format_summary(res['summary'], 'zm imitation')} ({time.time() - t0:.0f} s)")
    return res["summary"]


def _closed_loop(workdir: Path, data_dir: Path, cfg, params) -> None:
    """Closed-loop fruit trials of the z_M policy (force route off): the recorded layout of one training episode
    (replay: can it redo what it was trained on?) and two held-out layout seeds; one progress figure per trial."""
    from amc_jax.eval import closed_loop as cl

    t0 = time.time()
    policy = _inference_policy(cfg, params, use_force=False)
    parts = []
    for layouts, trials in (("replay", 1), ("heldout", 2)):
        ccfg = cl.ClosedLoopConfig(tasks=("fruit",), trials=trials, layouts=layouts)
        res = cl.run_closed_loop(policy, workdir / f"closed_loop_{layouts}", ccfg, progress=False,
                                 subtask_factory=cl.task_state_factory, dataset=str(data_dir))  # fmt: skip
        per = ", ".join(f"{100 * r['progress']:.0f}%" for r in res["trials"]["fruit"])
        parts.append(f"{layouts} {per}")
    print(f"[quickstart] zm closed loop, fruit, progress per trial: {'; '.join(parts)} "
          f"(records in {workdir}/closed_loop_*; {time.time() - t0:.0f} s)")  # fmt: skip


def _grounding(workdir: Path, data_dir: Path, zt_start, sets: dict | None = None, variant: str = "tiny") -> None:
    """Nearest-code accuracy and angle on held-out single-atom rows against updates (`amc_jax.eval.grounding`):
    z_T's view (vision-free, atomic prompt) over the z_T checkpoints, z_M's (full observation, native prompt) over
    the z_M ones; printed after each stage's last checkpoint and drawn to WORKDIR/grounding_curves.png."""
    dataset = LeRobotDataset(str(data_dir))
    if not select_episodes(dataset, splits=("heldout",)):
        print("[quickstart] grounding diagnostic skipped: the dataset has no held-out split (--regenerate)")
        return
    t0 = time.time()
    curves = {}
    for view, stage, start in (("zt", "zt", zt_start), ("zm", "zm", None)):
        cfg = _stage_config(stage, data_dir, None, None, sets, variant)
        model, _, _ = build_model(cfg)
        dcfg = grounding.view_data_config(cfg.data, view)

        def batches(dcfg=dcfg):
            return make_dataset(dcfg, split="heldout", train=False, num_epochs=1, global_batch=EVAL_BATCH)

        if start is None:  # z_M starts where z_T ended
            start = load_params(workdir / "zt")[0]
        pts = grounding.grounding_curve(
            LinenPolicy(model), workdir / stage, batches, codebooks, vision=view == "zm", start_params=start,
            episode_of=dataset.episode_of, family_of=lambda ep: episode_family(dataset.episode_meta(ep), ep),
        )  # fmt: skip
        curves[f"{stage} ({'full obs, native prompt' if view == 'zm' else 'vision-free, atomic prompt'})"] = pts
        last = pts[-1]
        label = f"{stage} after {last['step']} updates"
        print(f"[quickstart] {grounding.summary_line(last['report'], label)}")
        for line in grounding.family_lines(last.get("by_family", {})):  # atomic vs task episodes, n in both units
            print(f"[quickstart]   {stage} single-atom rows by episode family, {line}")
        for line in grounding.per_atom_lines(last["per_atom"]):  # which atoms fail, and as what they are read
            print(f"[quickstart]   {stage} single-atom rows by atom, {line}")
    png = grounding.plot_curves(curves, workdir / "grounding_curves.png")
    print(f"[quickstart] grounding curves: {png} ({time.time() - t0:.0f} s)")


def _evaluate(workdir: Path, data_dir: Path, sets: dict | None = None, variant: str = "tiny") -> None:
    # A guarded local import: the quickstart still finishes (and says so) where the steering protocol is missing.
    try:
        from amc_jax.eval.steering import run_quick
    except ImportError as e:
        print(f"[quickstart] steering evaluation skipped: amc_jax.eval.steering is not available ({e})")
        return
    cfg = _stage_config("zm", data_dir, None, None, sets, variant)
    params, _ = load_params(workdir / "zm")
    policy = _inference_policy(cfg, params)
    run_quick(policy, str(data_dir), str(workdir / "eval"))
    # Grounding vs execution: the same interventions with the requested mode's code as the prompted arm's
    # coordinate. Steering that appears only here means z_M names the wrong code; none here, the expert ignores it.
    print("[quickstart] the same interventions, oracle coordinate (the requested mode's code instead of z_M):")
    run_quick(policy, str(data_dir), str(workdir / "eval_oracle"), coordinate="oracle")
    _oracle_vs_policy(workdir / "eval_oracle", workdir / "eval")


def _oracle_vs_policy(oracle_dir: Path, policy_dir: Path) -> None:
    """Exact McNemar tests of the oracle coordinate against the policy's on the same interventions (all states)."""
    from amc_jax.eval import records as rec_lib
    from amc_jax.eval import steering_table as ST

    cmp = ST.compare(rec_lib.read_records(oracle_dir, "steering")[1], rec_lib.read_records(policy_dir, "steering")[1])
    for kind, c in cmp["all"].items():
        parts = [f"{name} {c[m]['k_a']} vs {c[m]['k_b']} of {c[m]['n']} (p {ST.pval(c[m]['p'])})"
                 for m, name in (("vs_empty", "Vs. Empty"), ("pair_sep", "pair separation"))]  # fmt: skip
        print(f"[quickstart] oracle vs policy coordinate, {kind.lower()}, same interventions: " + "; ".join(parts))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m amc_jax.quickstart", description=__doc__.splitlines()[0])
    p.add_argument("--workdir", default="runs/quickstart")
    p.add_argument("--eval", action=argparse.BooleanOptionalAction, default=True, help="atomic steering table")
    p.add_argument("--regenerate", action="store_true", help="regenerate the dataset even if it exists")
    p.add_argument("--steps", type=int, default=None, help="updates per stage (default: the tiny configs')")
    p.add_argument(
        "--atomic-episodes", type=int, default=None,
        help=f"training atomic episodes (default {QUICKSTART['atomic']}); with an existing dataset add --regenerate",
    )  # fmt: skip
    p.add_argument(
        "--task-episodes", type=int, default=None,
        help=f"training episodes per task family (default {QUICKSTART['task']}); existing data: --regenerate",
    )  # fmt: skip
    p.add_argument(
        "--heldout-task-episodes", type=int, default=None,
        help=f"held-out episodes per task family, scored by the grounding lines (default {QUICKSTART['task_heldout']}"
             "; the training episodes stay the same); existing data: --regenerate",
    )  # fmt: skip
    p.add_argument("--workers", type=int, default=2, help="simulation processes for the dataset (default 2)")
    p.add_argument(
        "--variant", choices=VARIANTS, default="tiny",
        help="model variant: tiny (the CPU default) or small (a GPU; the small tier's stage configs)",
    )  # fmt: skip
    p.add_argument(
        "--last-stage", choices=STAGES, default=STAGES[-1],
        help="train up to this stage (zm: the grounding and steering lines need only z_T and z_M; default b2)",
    )  # fmt: skip
    p.add_argument(
        "--image-mode", choices=("video", "png"), default="video",
        help="how a generated dataset stores its cameras (png: no PyAV needed to read them; default video)",
    )  # fmt: skip
    p.add_argument(
        "--allow-config-change", action="store_true",
        help="resume a stage whose checkpoint was trained under another config or dataset (e.g. the same training "
             "episodes with more held-out ones: re-score a finished run on them); default: refuse",
    )  # fmt: skip
    p.add_argument(
        "--set", dest="sets", action="append", default=[], metavar="[STAGE.]KEY=VALUE",
        help="stage-config override, e.g. zt.batch_size=32 (no STAGE prefix: every stage); repeatable",
    )  # fmt: skip
    args = p.parse_args(argv)
    _env.enable_compilation_cache()
    if args.steps is not None and args.steps < 1:
        p.error(f"--steps must be >= 1, got {args.steps}")  # before minutes of data generation
    if args.workers < 1:
        p.error(f"--workers must be >= 1, got {args.workers}")
    if args.atomic_episodes is not None and args.atomic_episodes < 1:
        p.error(f"--atomic-episodes must be >= 1, got {args.atomic_episodes}")
    if args.task_episodes is not None and args.task_episodes < 1:
        p.error(f"--task-episodes must be >= 1, got {args.task_episodes}")
    if args.heldout_task_episodes is not None and args.heldout_task_episodes < 1:
        p.error(f"--heldout-task-episodes must be >= 1, got {args.heldout_task_episodes}")
    sets = split_sets(args.sets)
    for stage in STAGES:  # every override is checked before minutes of data generation (a ConfigError: exit 2)
        load_config(f"{stage}.py:{args.variant}", sets[stage])

    t_start = time.time()
    workdir = Path(args.workdir).absolute()
    data_dir = workdir / "data"
    workdir.mkdir(parents=True, exist_ok=True)
    _dataset(
        data_dir,
        args.regenerate,
        args.atomic_episodes,
        args.workers,
        args.task_episodes,
        args.heldout_task_episodes,
        args.image_mode,
    )
    _labels(data_dir)
    _norm_stats(data_dir)
    prev = None
    results = {}
    first_init = None  # z_T's random init: what the codebook is compared against after each stage
    for stage in STAGES[: STAGES.index(args.last_stage) + 1]:
        t0 = time.time()
        cfg = _stage_config(stage, data_dir, prev, args.steps, sets, args.variant)
        start = _start_params(cfg, prev)
        first_init = start if first_init is None else first_init
        t1 = time.time()
        res = train(cfg, workdir / stage, allow_config_change=args.allow_config_change)
        t2 = time.time()
        # between (and after) the stages' loops a signal again ends the run at once, rc 75, saying what is kept
        from amc_jax import entry

        entry.exit_on_startup_signals(
            "python -m amc_jax.quickstart", when=f"after stage {stage}",
            saved=f"the stages up to {stage} are saved in {workdir} and the rerun continues from there",
        )  # fmt: skip
        before, after = _fixed_batch_losses(cfg, [start, res.state.params])
        dt = time.time() - t0
        results[stage] = (res, dt, before, after)
        prev = workdir / stage
        print(
            f"[quickstart] {stage}: {res.step} updates in {t2 - t1:.0f} s; fixed-batch loss {before:.4f} -> "
            f"{after:.4f} ({100 * (after / before - 1):+.0f}%, evaluated in {dt - (t2 - t1):.0f} s)"
        )
        line = _codebook_line(first_init, res.state.params) if stage in ("zt", "zm") else None
        if line:
            print(f"[quickstart] {stage}: {line}")
        if stage == "zm" and args.eval:
            _imitation(cfg, res.state.params)
            _closed_loop(workdir, data_dir, cfg, res.state.params)
    if args.eval:
        _grounding(workdir, data_dir, first_init, sets, args.variant)
    print("\n[quickstart] done in %.0f s. Outputs:" % (time.time() - t_start))
    for stage, (res, dt, before, after) in results.items():
        plot = res.workdir / "loss_curves.png"
        logged = _logged_losses(res.workdir)
        logged_txt = f"logged batch loss {logged[0]:.4f} -> {logged[1]:.4f}; " if logged else ""
        print(
            f"  {stage}: fixed-batch loss {before:.4f} -> {after:.4f}; {logged_txt}checkpoints {res.checkpoint_dir}  "
            f"loss curves {plot if plot.exists() else '-'}  ({dt:.0f} s)"
        )
    if args.eval:
        _evaluate(workdir, data_dir, sets, args.variant)
    print(f"[quickstart] total {time.time() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    from amc_jax import entry

    sys.exit(entry.run(main, prog="python -m amc_jax.quickstart"))
