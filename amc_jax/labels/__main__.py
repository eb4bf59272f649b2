"""Entry point: `python -m amc_jax.labels --dataset DIR --robot builtin|SPEC [--out DIR/amc_labels]`."""

from amc_jax import entry

entry.exit_on_startup_signals("python -m amc_jax.labels", when="before it finished")  # first: covers the imports

import amc_jax._env  # noqa: E402, F401  (MJX-on-CPU XLA flag before jax loads)
from amc_jax.labels.cli import main  # noqa: E402

raise SystemExit(entry.run(main, prog="python -m amc_jax.labels"))
