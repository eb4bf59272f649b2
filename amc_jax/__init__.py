"""amc_jax: Atomic Motion Coordinate on a pi0.5 backbone, in JAX/Flax.

See WORKSPACE.md for the layout and conventions, and the paper (shared/paper/amc.tex) for the method.
"""

__version__ = "0.1.0"
