"""`python -m amc_jax.eval --protocol steering|latent|force|closed_loop ...` (see amc_jax.eval.cli)."""

if __name__ == "__main__":  # first of all: a SIGTERM during the imports below already ends with rc 75 and one line
    from amc_jax import entry as _entry

    _entry.exit_on_startup_signals("python -m amc_jax.eval", when="before it finished")

import sys  # noqa: E402

import amc_jax._env  # noqa: F401  (CPU XLA flag before jax is imported)
from amc_jax import entry
from amc_jax.eval.cli import main

if __name__ == "__main__":
    sys.exit(entry.run(main, prog="python -m amc_jax.eval"))
