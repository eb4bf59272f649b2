"""The imitation sweep's dataset: N atomic episodes of the built-in simulator (32 x 32 images), FK labels, norm stats.

python experiments/imitation/make_data.py --out runs/imitation/data [--episodes 2]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import amc_jax._env  # noqa: F401  (the CPU XLA flag must be set before jax is first imported)

# isort: split
from amc_jax.data import compute_norm_stats
from amc_jax.data.norm import STATS_FILENAME
from amc_jax.labels.cli import main as labels_main
from amc_jax.lerobot import LeRobotDataset
from amc_jax.sim.generate import generate
from amc_jax.sim.generate import make_jobs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--episodes", type=int, default=2)
    args = p.parse_args(argv)
    out = Path(args.out)
    jobs = make_jobs(["atomic"], {"atomic": args.episodes}, {}, seed=0, image_size=(32, 32), render=True)
    generate(out, jobs, workers=1, image_mode="png", progress_bar=False)
    labels_main(["--dataset", str(out), "--no-progress"])
    compute_norm_stats(LeRobotDataset(str(out)), splits=("train",), progress=False).save(out / STATS_FILENAME)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
