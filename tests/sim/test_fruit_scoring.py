"""Shared progress normalisation (paper: 100 * s / S) and its input checks."""

from __future__ import annotations

import pytest

from amc_jax.sim import scoring


def test_progress_percent_values():
    assert scoring.progress_percent("plug", 3, 4) == 75.0
    assert scoring.progress_percent("vase", 5, 5) == 100.0
    assert scoring.progress_percent("fruit", 2, 3) == pytest.approx(200 / 3)
    assert scoring.progress_percent("fruit", 0, 4) == 0.0


@pytest.mark.parametrize(
    "args,match",
    [
        (("cooking", 1, 2), "unknown task family"),
        (("plug", 1, 5), "max_points 4"),
        (("vase", 6, 5), r"points must lie in \[0, 5"),
        (("fruit", -1, 3), "points must lie"),
        (("fruit", 1, 0), "positive finite"),
        (("fruit", 1, float("inf")), "positive finite"),
    ],
)
def test_progress_percent_rejects_bad_input(args, match):
    with pytest.raises(ValueError, match=match):
        scoring.progress_percent(*args)


def test_points_table_covers_the_scored_families():
    assert set(scoring.POINTS) == {"fruit", "plug", "vase"}
