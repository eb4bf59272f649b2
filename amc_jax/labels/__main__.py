"""Entry point: `python -m amc_jax.labels --dataset DIR --robot builtin|SPEC [--out DIR/amc_labels]`."""

import amc_jax._env  # noqa: F401  (MJX-on-CPU XLA flag before jax loads)
from amc_jax import entry
from amc_jax.labels.cli import main

raise SystemExit(entry.run(main, prog="python -m amc_jax.labels"))
