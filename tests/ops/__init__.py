"""Tests for amc_jax.ops."""
