"""Generate scripted-expert demonstrations of the built-in simulation as a LeRobot v3.0 dataset.

    python -m amc_jax.sim.generate --task fruit|plug|vase|atomic|all --episodes N --out DIR --workers K
        [--image-size 96] [--split train|ood|both] [--heldout-episodes N] [--seed S] [--preview]

Each episode is recorded by one worker process (its own MuJoCo model and renderer) and written by the parent in
job order, so the dataset is the same for any --workers. Episode seeds derive from (--seed, family, split, index,
attempt); an expert run that does not reach full progress is retried with the next attempt seed (up to
--max-attempts) unless --keep-failures. Train episodes are written before OOD ones, held-out ones last (info.json
splits are ranges).

DART copies (`--dart-sigma S [--dart-copies K] [--dart-tau T]`): each TRAINING layout is recorded once clean and K
more times while the robot executes the expert's command plus Ornstein-Uhlenbeck noise of std S rad on the arm
joints (`sim.perturb`), the frames keeping the clean command, so the dataset shows the way back to the expert's path
from states off it. The copies follow their clean episode and share its layout seed; a noisy run that misses full
progress is retried with a new noise draw on the same layout. OOD and held-out episodes stay clean (they are
evaluation data).

Held-out split (`--heldout-episodes N`, per family; atomic 4x with --task all): episodes of the TRAINING layout
distribution under their own seeds, written with split "heldout". Training, norm stats and the steering source all
read split "train" only, so these episodes are never seen in training: the latent analysis and the force ablation
evaluate on them (`amc_jax.eval`).

`quickstart_dataset(out_dir)` writes the default small dataset the tiny configs train on (the same as
`--task all --episodes 6 --split both --workers 2`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

# Headless Linux: offscreen EGL (stack.md). MuJoCo fixes its GL backend when first imported, so set it first.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from amc_jax.sim import vocab  # noqa: E402
from amc_jax.sim.perturb import ExecutionNoise  # noqa: E402

# Same counts as `--task all --episodes 6 --split both` (atomic 4x, OOD a quarter, at least 1 per family).
# *_heldout: episodes of the training layout under their own seeds (split "heldout"), for the quickstart's grounding
# diagnostic (training never reads them); the CLI's --heldout-episodes 1 (atomic 4x)
QUICKSTART = {"atomic": 72, "task": 6, "atomic_ood": 1, "task_ood": 1, "atomic_heldout": 4, "task_heldout": 1}


SPLITS = ("train", "ood", "heldout")  # dataset splits, in the order they are written
LAYOUT_SPLIT = {"train": "train", "ood": "ood", "heldout": "train"}  # the layout distribution each is drawn from


@dataclasses.dataclass(frozen=True)
class Job:
    family: str
    split: str
    index: int
    base_seed: int
    image_size: tuple[int, int]
    render: bool
    max_attempts: int
    keep_failures: bool
    noise: ExecutionNoise | None = None  # DART copies' execution noise (training jobs only)
    copies: int = 0  # noisy copies of the layout recorded after the clean episode
    noise_draws: int = 10  # noise draws tried per copy before it is dropped (a perturbed expert misses more often)

    def seed(self, attempt: int) -> int:
        fam = vocab.FAMILIES.index(self.family)
        spl = SPLITS.index(self.split)  # train 0, ood 1 (the seeds of datasets written before), heldout 2
        ss = np.random.SeedSequence([int(self.base_seed), fam, spl, int(self.index), int(attempt)])
        return int(ss.generate_state(1)[0] & 0x7FFFFFFF)

    def noise_seed(self, attempt: int, copy: int, draw: int) -> int:
        # a stream of its own (the trailing 1): no noise seed equals a layout seed of the same job
        ss = np.random.SeedSequence([int(self.base_seed), int(self.index), int(attempt), int(copy), int(draw), 1])
        return int(ss.generate_state(1)[0] & 0x7FFFFFFF)


def _worker_init() -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    # one llvmpipe thread per worker: the workers already fill the cores
    os.environ.setdefault("LP_NUM_THREADS", "1")


def run_job(job: Job):
    """Record one layout's episodes (retrying failed expert runs): the clean one, then its `job.copies` noisy copies.
    Returns ([episode ...] in write order, empty when the clean run never succeeded, [summary per attempt])."""
    from amc_jax.sim.recorder import record_episode
    from amc_jax.sim.tasks import make_task

    task = make_task(job.family).for_episode(job.index)  # atomic: the episode's cell of the balanced schedule
    summaries = []

    def record(attempt, copy=0, draw=0):
        t0, c0 = time.perf_counter(), time.process_time()
        noisy = copy > 0
        ep, summary = record_episode(
            task, job.seed(attempt), LAYOUT_SPLIT[job.split], image_size=job.image_size, render=job.render,
            dataset_split=job.split, noise=job.noise if noisy else None,
            noise_seed=job.noise_seed(attempt, copy, draw) if noisy else 0,
        )  # fmt: skip
        summary.update(
            {
                "index": job.index,
                "attempt": attempt,
                "copy": copy,
                "written": False,
                "seconds": time.perf_counter() - t0,
                "cpu_seconds": time.process_time() - c0,  # all threads of the worker (llvmpipe included)
            }
        )
        summaries.append(summary)
        ok = bool(summary["success"] or job.keep_failures)
        summary["written"] = ok
        return ep, ok

    for attempt in range(job.max_attempts):
        ep, ok = record(attempt)
        if not ok:
            continue
        episodes = [ep]
        for copy in range(1, job.copies + 1):
            for draw in range(job.noise_draws):  # a new noise draw, the same layout
                ep, ok = record(attempt, copy, draw)
                if ok:
                    episodes.append(ep)
                    break
        return episodes, summaries
    return [], summaries


def make_jobs(
    families, episodes: dict[str, int], ood_episodes: dict[str, int], *, seed: int, image_size, render: bool,
    max_attempts: int = 3, keep_failures: bool = False, heldout_episodes: dict[str, int] | None = None,
    noise: ExecutionNoise | None = None, noise_copies: int = 1,
) -> list[Job]:  # fmt: skip
    """noise / noise_copies: DART copies of every training layout (module docstring); none when noise is None."""
    if noise is not None and noise_copies < 1:
        raise ValueError(f"DART noise needs at least one noisy copy per layout, got noise_copies={noise_copies}")
    jobs = []
    for split, counts in (("train", episodes), ("ood", ood_episodes), ("heldout", heldout_episodes or {})):
        dart = noise if split == "train" and noise is not None and noise.sigma > 0 else None
        for fam in families:
            for i in range(int(counts.get(fam, 0))):
                jobs.append(Job(fam, split, i, seed, tuple(image_size), render, max_attempts, keep_failures,
                                noise=dart, copies=noise_copies if dart is not None else 0))  # fmt: skip
    return jobs


def generate(
    out_dir: str | Path,
    jobs: list[Job],
    *,
    workers: int = 1,
    image_mode: str = "video",
    video_codec: str = "libsvtav1",
    overwrite: bool = False,
    progress_bar: bool = True,
    preview: bool = False,
) -> dict:
    """Record `jobs` with `workers` processes and write them to out_dir; returns the generation report."""
    from tqdm import tqdm

    from amc_jax.lerobot import DatasetWriter
    from amc_jax.sim.recorder import FEATURE_NAMES
    from amc_jax.sim.recorder import INFO_EXTRA

    if not jobs:
        raise ValueError("no episodes to generate")
    out = Path(out_dir)
    t_start, c_start = time.perf_counter(), time.process_time()
    report = {"episodes": [], "dropped": [], "jobs": len(jobs)}
    extra = json.loads(json.dumps(INFO_EXTRA))
    extra["amc"]["image_size"] = list(jobs[0].image_size)
    extra["amc"]["generator_seed"] = jobs[0].base_seed
    noisy = [j for j in jobs if j.copies]
    if noisy:
        extra["amc"]["execution_noise"] = {**noisy[0].noise.to_json(), "copies_per_train_layout": noisy[0].copies}
    writer = DatasetWriter(
        out, fps=30, image_mode=image_mode, video_codec=video_codec, feature_names=FEATURE_NAMES,
        extra_info=extra, overwrite=overwrite,
    )  # fmt: skip
    bar = tqdm(total=len(jobs), desc="episodes", unit="ep", disable=not progress_bar, file=sys.stderr)
    frames = 0
    sim_seconds = 0.0

    def consume(result):
        nonlocal frames, sim_seconds
        episodes, summaries = result
        sim_seconds += sum(s["seconds"] for s in summaries)
        if not episodes:
            report["dropped"].append(summaries)
        for ep in episodes:
            writer.add_episode(ep)
            frames += ep.length
        report["episodes"] += [s for s in summaries if s["written"]]
        report.setdefault("attempts", []).extend(summaries)
        bar.update(1)
        bar.set_postfix(frames=frames, fps=f"{frames / max(time.perf_counter() - t_start, 1e-9):.0f}")

    try:
        if workers <= 1:
            _worker_init()
            for job in jobs:
                consume(run_job(job))
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_worker_init) as pool:
                for result in pool.imap(run_job, jobs):
                    consume(result)
        if not report["episodes"]:
            raise RuntimeError("every expert run failed: nothing to write")
        writer.finalize()
    finally:
        bar.close()
    wall = time.perf_counter() - t_start
    parent_cpu = time.process_time() - c_start
    attempts = report.pop("attempts")
    worker_cpu = sum(a["cpu_seconds"] for a in attempts) if workers > 1 else 0.0
    report.update(
        {
            "frames": frames,
            "wall_seconds": wall,
            "frames_per_second": frames / wall,
            "sim_frames_per_second_per_worker": sum(a["frames"] for a in attempts) / max(sim_seconds, 1e-9),
            # CPU time is what an idle machine would need: wall on K idle cores ~ cpu_seconds_total / K
            "cpu_seconds_total": worker_cpu + parent_cpu,
            "cpu_seconds_parent": parent_cpu,
            "cpu_ms_per_frame": 1000 * (worker_cpu + parent_cpu) / max(frames, 1),
            "workers": workers,
            "image_mode": image_mode,
            "success_rate": {
                fam: float(np.mean([a["success"] for a in attempts if a["family"] == fam]))
                for fam in sorted({a["family"] for a in attempts})
            },
        }
    )
    (out / "meta" / "amc_generation.json").write_text(json.dumps(report, indent=1) + "\n")
    if preview:
        from amc_jax.sim.preview import preview_dataset

        report["previews"] = [str(p) for p in preview_dataset(out)]
    return report


def quickstart_dataset(
    out_dir: str | Path, *, workers: int = 2, seed: int = 0, image_size=(96, 96), overwrite: bool = True,
    progress_bar: bool = False, atomic_episodes: int | None = None, task_episodes: int | None = None,
    heldout_task_episodes: int | None = None, image_mode: str = "video",
) -> Path:  # fmt: skip
    """The default small dataset: 72 atomic + 6 per task family (train), 1 per family (OOD, atomic included: the
    quickstart evaluates no OOD split) and 4 atomic + 1 per family held out (split "heldout", training layouts), 96x96.
    `atomic_episodes` replaces the 72, `task_episodes` the 6 per task family (the held-out and OOD episodes stay),
    `heldout_task_episodes` the 1 held-out episode per task family (an episode's layout depends only on its family,
    split and index, so the training episodes and the first held-out ones stay the same: runs stay paired).
    `image_mode` "png" stores the cameras as PNG frames instead of mp4 (no PyAV needed to read them: lent GPUs).

    72 atomic episodes are three cycles of the balanced schedule (`sim.tasks.atomic_schedule`: one cycle of 24 runs
    every atom of each arm once as a single and in duals), so z_T sees each atom from three start poses. With one
    cycle, z_T told the atoms apart by their episode's state path as well as by the prompt, and read a held-out
    episode by its state (experiments/grounding).

    Same as `python -m amc_jax.sim.generate --task all --episodes 6 --atomic-episodes 72 --split both --ood-episodes 1
    --heldout-episodes 1 --workers 2 --out DIR`.
    """
    from amc_jax.sim.tasks import available_families

    fams = available_families()
    n_atomic = QUICKSTART["atomic"] if atomic_episodes is None else int(atomic_episodes)
    n_task = QUICKSTART["task"] if task_episodes is None else int(task_episodes)
    train = {f: n_atomic if f == "atomic" else n_task for f in fams}
    ood = {f: QUICKSTART["atomic_ood"] if f == "atomic" else QUICKSTART["task_ood"] for f in fams}
    n_task_heldout = QUICKSTART["task_heldout"] if heldout_task_episodes is None else int(heldout_task_episodes)
    heldout = {f: QUICKSTART["atomic_heldout"] if f == "atomic" else n_task_heldout for f in fams}
    jobs = make_jobs(fams, train, ood, seed=seed, image_size=image_size, render=True, heldout_episodes=heldout)
    generate(out_dir, jobs, workers=workers, overwrite=overwrite, progress_bar=progress_bar, image_mode=image_mode)
    return Path(out_dir)


def _image_size(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    try:
        size = (int(parts[0]), int(parts[-1]))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--image-size must be N or HxW, got {text!r}") from None
    if len(parts) > 2 or min(size) < 8:
        raise argparse.ArgumentTypeError(f"--image-size must be N or HxW with sides >= 8, got {text!r}")
    return size


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m amc_jax.sim.generate", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="all", choices=[*vocab.FAMILIES, "all"])
    p.add_argument("--episodes", type=int, default=6, help="train episodes per family")
    p.add_argument("--atomic-episodes", type=int, default=None, help="train atomic episodes with --task all (4x)")
    p.add_argument("--ood-episodes", type=int, default=None, help="OOD episodes per family with --split both/ood")
    p.add_argument("--out", required=True)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--image-size", type=_image_size, default=(96, 96), help="N or HxW (default 96)")
    p.add_argument("--split", choices=["train", "ood", "both"], default="train")
    p.add_argument("--heldout-episodes", type=int, default=0,
                   help="held-out episodes per family (training layouts, own seeds, split 'heldout'; atomic 4x with "
                   "--task all): evaluation data that training never reads")  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-mode", choices=["video", "png"], default="video")
    p.add_argument("--video-codec", choices=["libsvtav1", "libx264"], default="libsvtav1")
    p.add_argument("--max-attempts", type=int, default=3)
    p.add_argument("--keep-failures", action="store_true", help="keep expert runs that miss full progress")
    p.add_argument("--no-images", action="store_true", help="skip rendering (state/action/wrench only)")
    p.add_argument("--preview", action="store_true", help="write PNG contact sheets of the cameras per family")
    p.add_argument("--dart-sigma", type=float, default=0.0,
                   help="DART: record noisy copies of each training layout, OU noise of this std (rad) on the arm "
                   "joints (0 = clean only)")  # fmt: skip
    p.add_argument("--dart-copies", type=int, default=1, help="DART: noisy copies per training layout")
    p.add_argument("--dart-tau", type=float, default=15.0, help="DART: noise correlation time (control steps)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    if args.episodes < 0 or args.workers < 1 or args.heldout_episodes < 0:
        p.error("--episodes and --heldout-episodes must be >= 0 and --workers >= 1")
    if args.dart_copies < 1:
        p.error(f"--dart-copies must be >= 1, got {args.dart_copies}")
    try:
        noise = ExecutionNoise(args.dart_sigma, args.dart_tau) if args.dart_sigma > 0 else None
    except ValueError as e:
        p.error(str(e))

    from amc_jax.sim.tasks import available_families

    if args.task == "all":
        fams = available_families()
        missing = sorted(set(vocab.FAMILIES) - set(fams))
        if missing:
            print(f"note: task families not implemented yet, skipped: {missing}", file=sys.stderr)
    else:
        fams = (args.task,)
    n_train = {f: args.episodes for f in fams}
    if args.task == "all" and "atomic" in fams:
        n_train["atomic"] = args.atomic_episodes if args.atomic_episodes is not None else 4 * args.episodes
    n_ood_default = {f: max(1, n // 4) for f, n in n_train.items()}
    n_ood = {f: args.ood_episodes if args.ood_episodes is not None else n_ood_default[f] for f in fams}
    if args.split == "train":
        n_ood = {}
    elif args.split == "ood":
        n_train, n_ood = {}, (n_ood if args.ood_episodes is not None else dict(n_train))
    n_heldout = {f: args.heldout_episodes * (4 if args.task == "all" and f == "atomic" else 1) for f in fams}
    if args.split != "ood" and not sum(n_train.values()):
        p.error(f"--episodes {args.episodes} with --split {args.split} generates no training episodes (use --split ood "
                "for an OOD-only dataset)")  # fmt: skip
    jobs = make_jobs(
        fams, n_train, n_ood, seed=args.seed, image_size=args.image_size, render=not args.no_images,
        max_attempts=args.max_attempts, keep_failures=args.keep_failures, heldout_episodes=n_heldout,
        noise=noise, noise_copies=args.dart_copies,
    )  # fmt: skip
    report = generate(
        args.out, jobs, workers=args.workers, image_mode=args.image_mode, video_codec=args.video_codec,
        overwrite=args.overwrite, progress_bar=not args.quiet, preview=args.preview and not args.no_images,
    )  # fmt: skip
    print(
        f"wrote {len(report['episodes'])} episodes ({report['frames']} frames) to {args.out} in "
        f"{report['wall_seconds']:.1f} s: {report['frames_per_second']:.1f} frames/s with {args.workers} workers; "
        f"{len(report['dropped'])} dropped; success rate per attempt {report['success_rate']}; "
        f"CPU {report['cpu_seconds_total']:.0f} s ({report['cpu_ms_per_frame']:.1f} ms/frame)"
    )
    for path in report.get("previews", []):
        print(f"preview: {path}")
    return 0


if __name__ == "__main__":
    from amc_jax import entry

    raise SystemExit(entry.run(main, prog="python -m amc_jax.sim.generate"))
