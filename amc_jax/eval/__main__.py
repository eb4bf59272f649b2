"""`python -m amc_jax.eval --protocol steering|latent|force|closed_loop ...` (see amc_jax.eval.cli)."""

import sys

import amc_jax._env  # noqa: F401  (CPU XLA flag before jax is imported)
from amc_jax import entry
from amc_jax.eval.cli import main

if __name__ == "__main__":
    sys.exit(entry.run(main, prog="python -m amc_jax.eval"))
