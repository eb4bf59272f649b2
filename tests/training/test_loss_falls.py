"""Each stage's loss falls on the real tiny AMCPolicy over a short run on simulated data (issue 7).

One module fixture records a small dataset with `amc_jax.sim` (4 atomic episodes, 32x32 PNG frames), writes its FK
labels and norm stats, then trains z_T -> z_M -> B1 -> B2 with the tiny configs of `configs/` (their lr, warmup and
schedule; fewer steps and batch 8 to stay fast), each stage initialized from the previous stage's params through
`init_train_state(init_from=...)`, the path `amc_jax.train` takes for `init_from`. Before and after each stage the
stage objective is evaluated on fixed batches with fixed flow noise and time: the jitted train step, called on a copy
of the state with step 0, returns the loss of the params it was given (no second compile).

The fixed batches come from the training episodes (no augmentation, their own shuffle). Held-out episodes do not
measure optimization at this size: with 4 training episodes the quantile-normalized actions of an unseen episode
reach |x| ~ 9 (train range [-1, 1]), and the loss on 2 unseen atomic episodes rose or barely moved (z_T 7.15 ->
6.39, z_M 4.96 -> 5.29, B2 6.84 -> 7.50; on an OOD episode z_M 1.32 -> 1.41, B2 1.22 -> 1.27; 60/60/40/60
updates) while the fixed training batches fell as below. What this test guards is that each stage's update lowers
its own objective through the stage's trainable groups: it fails if the update were zero, if the mask froze the
groups the loss depends on, or if the loss read tensors the trained parameters do not reach (a batch key, a stopped
gradient). The formulas themselves are checked against references in test_losses.py.

Each stage's jitted step compiles once over its updates and fixed-batch probes (`chex.assert_max_traces` around
`step.train_step`): the step count, the lr position, new loader batches and fresh state copies never retrace it.

z_M runs its base objective only: its final continuation / stabilization phases would each add a compile, and their
terms are checked in test_step.py and test_losses.py.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax.config import load_config
from amc_jax.data import make_dataset
from amc_jax.nn.routes import build_model
from amc_jax.training import optim
from amc_jax.training import sharding as shd
from amc_jax.training import step as step_mod
from amc_jax.training.model_view import LinenPolicy
from amc_jax.training.stages import trainable_mask
from amc_jax.training.state import init_train_state
from amc_jax.training.step import StageStep
from amc_jax.training.step import jit_train_step

pytestmark = pytest.mark.slow

FAST = {"xla_backend_optimization_level": 0}
STAGES = ("zt", "zm", "b1", "b2")
STEPS = {"zt": 50, "zm": 40, "b1": 30, "b2": 50}
BATCH = 8
EVAL_BATCHES = 2  # fixed batches of BATCH examples (the training shape: the eval reuses the step's compile)
EVAL_KEY = 1234
# Fixed-batch loss after / before must stay below these. Measured with this file's settings (2-core CPU, seed 0):
#   zt 0.480 (3.295 -> 1.581), zm 0.747 (1.342 -> 1.002), b1 0.268 (0.216 -> 0.058), b2 0.617 (1.046 -> 0.646).
# An optimizer that did nothing gives 1.0; the bounds leave about 0.1 of headroom over the measurements.
MAX_RATIO = {"zt": 0.6, "zm": 0.85, "b1": 0.5, "b2": 0.75}


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory):
    from amc_jax.data import compute_norm_stats
    from amc_jax.data.norm import STATS_FILENAME
    from amc_jax.labels.cli import main as labels_main
    from amc_jax.lerobot import LeRobotDataset
    from amc_jax.sim.generate import generate
    from amc_jax.sim.generate import make_jobs

    out = tmp_path_factory.mktemp("loss_falls") / "ds"
    jobs = make_jobs(["atomic"], {"atomic": 4}, {}, seed=0, image_size=(32, 32), render=True)
    generate(out, jobs, workers=1, image_mode="png", progress_bar=False)
    assert labels_main(["--dataset", str(out), "--no-progress"]) == 0
    compute_norm_stats(LeRobotDataset(str(out)), splits=("train",), progress=False).save(out / STATS_FILENAME)
    return out


_TRAIN_STEP = step_mod.train_step


def _fresh_copy(tree, sharding):
    """The state on new device buffers: the train step donates its state, so a probe must not alias the live one."""
    return jax.device_put(jax.device_get(tree), sharding)


def _run_stage(stage: str, data_dir, init_from, mesh) -> dict:
    # the ratios below were measured at the authors' z_M teacher weight (tiny's default is 0.5 since)
    pin = ["loss.w_teacher=0.05"] if stage == "zm" else []
    cfg = load_config(f"{stage}.py:tiny,dataset={data_dir},steps={STEPS[stage]},batch={BATCH}", pin)
    assert cfg.xla_opt_level == 0 and cfg.num_steps == STEPS[stage]
    model, init_params, shapes = build_model(cfg)
    mask = trainable_mask(shapes, stage)
    lr_fn = optim.make_schedule(cfg.schedule)
    tx = optim.make_optimizer(lr_fn, mask, cfg.optim)
    state, sharding = init_train_state(
        init_params, tx, jax.random.key(cfg.seed), mesh, init_from=init_from, compiler_options=FAST
    )
    step_fn = jit_train_step(
        LinenPolicy(model), StageStep(cfg.loss, mask, lr_fn), mesh, sharding, compiler_options=FAST
    )
    fixed_it = iter(make_dataset(cfg.data, split="train", seed=7, global_batch=BATCH, train=False))
    fixed = [shd.shard_batch(next(fixed_it), mesh) for _ in range(EVAL_BATCHES)]
    eval_rng = jax.random.key(EVAL_KEY)

    def fixed_loss(st) -> float:
        probe = st.replace(step=jnp.zeros_like(st.step))  # step 0: the same noise / time at every evaluation
        return float(np.mean([float(step_fn(_fresh_copy(probe, sharding), b, eval_rng)[1]["loss"]) for b in fixed]))

    before = fixed_loss(state)
    train_it = iter(make_dataset(cfg.data, split="train", seed=cfg.seed, global_batch=BATCH))
    rng = jax.random.key(cfg.seed + 1)
    batch_losses = []
    for _ in range(cfg.num_steps):
        state, metrics = step_fn(state, shd.shard_batch(next(train_it), mesh), rng)
        batch_losses.append(float(metrics["loss"]))
    after = fixed_loss(state)
    return {"before": before, "after": after, "again": fixed_loss(state), "batch": np.asarray(batch_losses),
            "params": jax.device_get(state.params)}  # fmt: skip


@pytest.fixture(scope="module")
def chain(sim_data):
    mesh = shd.make_mesh(1, devices=jax.devices()[:1])
    out, prev = {}, None
    with jax.set_mesh(mesh), pytest.MonkeyPatch.context() as mp:
        for stage in STAGES:
            chex.clear_trace_counter()  # a second trace of this stage's step raises AssertionError
            mp.setattr(step_mod, "train_step", chex.assert_max_traces(_TRAIN_STEP, n=1))
            out[stage] = _run_stage(stage, sim_data, prev, mesh)
            prev = out[stage]["params"]
    for s, r in out.items():
        print(f"{s}: fixed-batch loss {r['before']:.4f} -> {r['after']:.4f} (ratio {r['after'] / r['before']:.3f})")
    return out


@pytest.mark.parametrize("stage", STAGES)
def test_fixed_batch_loss_falls(chain, stage):
    r = chain[stage]
    assert np.isfinite(r["before"]) and np.isfinite(r["after"]) and np.all(np.isfinite(r["batch"]))
    assert r["again"] == r["after"], "the fixed-batch evaluation is not deterministic"
    assert r["after"] < MAX_RATIO[stage] * r["before"], (stage, r["before"], r["after"])


def test_stages_chain_params(chain):
    """Each stage moved only (and some of) its own groups, so every stage started from the previous one's output."""
    from amc_jax.paths import flatten
    from amc_jax.training.stages import get_stage
    from amc_jax.training.stages import group_of

    flat = {s: flatten(chain[s]["params"]) for s in STAGES}
    for prev, cur in zip(STAGES[:-1], STAGES[1:]):
        moved = {group_of(k) for k in flat[cur] if not np.array_equal(flat[cur][k], flat[prev][k])}
        assert moved and moved <= set(get_stage(cur).trainable), (cur, sorted(moved))
