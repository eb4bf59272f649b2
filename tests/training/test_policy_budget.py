"""Parameter budget of the paper variant via eval_shape (no allocation): paper Sec. training, 34.56M + 12.40M."""

import numpy as np
import pytest

from amc_jax.training import budget
from amc_jax.training import stages


@pytest.fixture(scope="module")
def paper():
    return budget.policy_budget("paper")


def test_paper_budget_within_5_percent(paper):
    assert abs(paper.routes["atomic"] / 34.56e6 - 1) < 0.05
    assert abs(paper.routes["force"] / 12.40e6 - 1) < 0.05
    assert abs(paper.added / 46.96e6 - 1) < 0.05
    assert abs(paper.routes["backbone"] / 3.353e9 - 1) < 1e-3
    assert abs(paper.added_fraction - 0.0140) < 0.0007


def test_paper_budget_line_by_line(paper):
    """Recount the atomic and force routes from the widths (independent of the module code)."""
    d0, d1, z, layers = 2048, 1024, 512, 18
    dense = lambda i, o: i * o + o  # noqa: E731
    ln = lambda n: 2 * n  # noqa: E731
    xattn = ln(d1) + dense(d1, 512) + 2 * dense(z, 512) + dense(512, d1)  # 2 heads x 256
    heads = 2 * (dense(d0, 1024) + dense(1024, z)) + 2 * dense(d0, 4)
    amc_rest = 2 * 13 * z + 4 * d0 + 2 * 4 * z + dense(z, 1024) + dense(1024, z) + 2 * z + ln(z)
    assert paper.groups["atomic"] + paper.groups["codebook"] == layers * xattn + heads + amc_rest
    w, f, c = 512, 3072, 22
    block = ln(w) + 4 * dense(w, w) + ln(w) + dense(w, f) + dense(f, w)
    encoder = dense(4 * c, w) + 30 * w + 2 * block + ln(w) + 2 * w * z + 2 * z
    adapter = dense(z, z) + ln(z) + 4 * dense(z, z) + dense(z, 2048) + dense(2048, z)
    assert paper.groups["force_encoder"] == encoder
    assert paper.groups["force_adapter"] == adapter
    assert paper.routes["force"] == encoder + adapter
    assert paper.training_only == paper.groups["force_predictor"] > 0  # the GRU is not deployed


def test_stage_counts_and_table(paper):
    total = sum(paper.groups.values())
    for name, st in stages.STAGES.items():
        c = paper.stages[name]
        assert c["trainable"] + c["frozen"] == total
        assert c["trainable"] == sum(paper.groups[g] for g in st.trainable)
    text = paper.table()
    assert "atomic" in text and "paper 34.56M" in text and "b2" in text


def test_tiny_budget_runs():
    b = budget.policy_budget("tiny")
    assert b.routes["atomic"] > 0 and b.routes["force"] > 0
    assert np.isclose(b.deployed, sum(b.routes.values()))
