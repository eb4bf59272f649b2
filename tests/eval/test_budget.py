"""Training budgets: the committed step x batch of every stage along init_from (real orbax checkpoints, assets only),
a stage cut short marked incomplete, matched (steps, batch) plans, and the planner CLI on the stage configs."""

import jax.numpy as jnp
import numpy as np
import optax
import pytest

from amc_jax.eval import budget as B
from amc_jax.training import checkpoints as ck
from amc_jax.training.state import TrainState


def _stage(root, name, step, num_steps, batch, init_from=None, with_config=True):
    d = root / name
    c = ck.Checkpointer(d / "checkpoints", async_save=False)
    state = TrainState(step=jnp.asarray(step), params={"w": np.zeros(3, np.float32)}, opt_state=(), ema_params=None,
                       tx=optax.sgd(0.1))  # fmt: skip
    cfg = {"name": name, "stage": name, "route": "amc", "num_steps": num_steps, "batch_size": batch,
           "init_from": None if init_from is None else str(init_from)}  # fmt: skip
    c.save(state, assets={"config": cfg} if with_config else {"norm_stats": None}, force=True)
    c.close()
    return d


def test_checkpoint_budget_follows_init_from(tmp_path):
    zt = _stage(tmp_path, "zt", 5, 5, 8)
    zm = _stage(tmp_path, "zm", 3, 5, 8, init_from=zt)  # killed at step 3 of 5
    b2 = _stage(tmp_path, "b2", 4, 4, 16, init_from=zm / "checkpoints")
    got = B.checkpoint_budget(b2)
    assert (got["updates"], got["samples"]) == (5 + 3 + 4, 5 * 8 + 3 * 8 + 4 * 16)
    assert [c["name"] for c in got["chain"]] == ["b2", "zm", "zt"] and not got["complete"]
    assert B.describe(got) == "12 / 128*"
    full = B.checkpoint_budget(zt)
    assert full["complete"] and B.describe(full) == "5 / 40"
    assert ck.load_assets(zm / "checkpoints" / "3")[0] == 3
    bare = _stage(tmp_path, "bare", 2, 2, 4, with_config=False)
    with pytest.raises(B.BudgetError, match="no config asset"):
        B.checkpoint_budget(bare)
    with pytest.raises(B.BudgetError, match="cannot be read"):
        B.checkpoint_budget(tmp_path / "missing")
    assert B.describe({"updates": None, "error": "x"}) == "?"


def test_matched_run():
    target = B.total([B.Budget.of(250, 8), B.Budget.of(250, 8), B.Budget.of(250, 8), B.Budget.of(250, 16)])
    assert target == B.Budget(1000, 10000) and B.matched_run(target) == (1000, 10)
    assert B.matched_run(B.Budget.of(250, 8) + B.Budget.of(250, 8)) == (500, 8)
    with pytest.raises(B.BudgetError, match="mean batch"):
        B.matched_run(B.Budget.of(250, 8) + B.Budget.of(100, 16))
    with pytest.raises(B.BudgetError):
        B.Budget(-1, 0)


def test_planner_cli_reads_the_stage_configs(capsys):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "tools" / "matched_budget.py"
    spec = importlib.util.spec_from_file_location("matched_budget", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    # tiny: z_T at batch 32, z_M and B1 at 8, B2 at 16 (configs/common.py): 30 x (32 + 8 + 8 + 16) = 120 x 16
    assert mod.main(["--variant", "tiny", "--stage", "zt=30", "--stage", "zm=30", "--stage", "b1=30",
                     "--stage", "b2=30"]) == 0  # fmt: skip
    assert capsys.readouterr().out.split() == ["120", "16"]
    mod.main(["--variant", "tiny", "--stage", "zt=30", "--stage", "zm=30", "--set", "batch_size=4"])
    assert capsys.readouterr().out.split() == ["60", "4"]
    with pytest.raises(SystemExit, match="mean batch"):
        mod.main(["--variant", "tiny", "--stage", "b1=30", "--stage", "b2=20"])
