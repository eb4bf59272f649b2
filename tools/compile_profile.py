"""Where a training run's start-up time goes: `python tools/compile_profile.py TRAIN-ARGS...` runs `amc_jax.train`
with the same arguments and prints, after it, JAX's own compile events summed over the process (jax.monitoring):
tracing, lowering to MLIR, backend (XLA) compilation, and the persistent cache's hits and retrieval time.

    python tools/compile_profile.py --config configs/zm.py:steps=20,variant=tiny,dataset=DIR --workdir DIR \\
      --set init_from=ZT --set progress=false        # figures: experiments/performance/compile.md

Run it with `PYTHONPATH=.` from the repository root when another checkout is installed (a script's own folder, not
the working directory, is first on sys.path).
"""

from __future__ import annotations

import collections
import sys
import time

import amc_jax._env  # noqa: F401  (the CPU XLA flag before jax is imported)

# isort: split
from jax import monitoring

from amc_jax import entry
from amc_jax.train import main

KEYS = ("compile", "trace", "mlir", "cache")


def run(argv: list[str]) -> int:
    total: dict[str, float] = collections.defaultdict(float)
    count: collections.Counter = collections.Counter()

    def on_duration(event: str, duration: float, **kw) -> None:
        total[event] += duration
        count[event] += 1

    def on_event(event: str, **kw) -> None:
        count[event] += 1

    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(on_event)
    t0 = time.perf_counter()
    rc = entry.run(main, argv, prog="python -m amc_jax.train")
    print(f"process: {time.perf_counter() - t0:.1f} s (rc {rc})")
    for k in sorted(total):
        if any(w in k for w in KEYS):
            print(f"{k}: {total[k]:.2f} s in {count[k]}")
    for k in sorted(count):
        if k not in total and any(w in k for w in KEYS):
            print(f"{k}: {count[k]}")
    return rc


if __name__ == "__main__":
    sys.exit(run(sys.argv[1:]))
