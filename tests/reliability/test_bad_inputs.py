"""Bad inputs across the command lines: each one exits 2 (usage) or 1 (runtime) with one error line naming the
problem, no traceback, and fails before any model is built (most before any data is read).

Each case calls the CLI's `main` through `amc_jax.entry.run`, exactly what its `__main__` does; two cases run the
real `python -m` / script entry points in a subprocess to pin that path too.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from amc_jax import entry

from .conftest import REPO
from .conftest import error_line
from .conftest import run_py
from .conftest import write_tiny_dataset

B1 = ["--config", "configs/b1.py:tiny", "--workdir", "{wd}", "--set", "progress=false", "--set", "tensorboard=false"]


def _tool(name: str):
    spec = importlib.util.spec_from_file_location(f"_tool_{name}", REPO / "tools" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def _main(cli: str):
    if cli == "train":
        from amc_jax.train import main
    elif cli == "eval":
        from amc_jax.eval.cli import main
    elif cli == "labels":
        from amc_jax.labels.cli import main
    elif cli == "generate":
        from amc_jax.sim.generate import main
    elif cli == "quickstart":
        from amc_jax.quickstart import main
    else:
        main = _tool(cli)
    return main


def call(cli: str, argv: list[str]) -> int:
    """entry.run(main, argv) with the process-wide logging setup it makes undone afterwards (pytest's handlers)."""
    root, pkg = logging.getLogger(), logging.getLogger("amc_jax")
    saved = root.handlers[:], root.level, pkg.level
    try:
        return entry.run(_main(cli), argv, prog=cli)
    finally:
        root.handlers[:] = saved[0]
        root.setLevel(saved[1])
        pkg.setLevel(saved[2])


# ------------------------------------------------------------------------------------------------ broken datasets
def _nan_state(e, fr):
    if e == 1:
        fr["observation.state"][7, 2] = np.nan


def _huge_joint(e, fr):
    if e == 2:
        fr["observation.state"][3:9, 9] = 1e6


def _gripper_50(e, fr):
    if e == 0:
        fr["observation.state"][4, 7] = 50.0


def _inf_wrench(e, fr):
    if e == 1:
        fr["observation.wrench"][5, 2, 1, 4] = np.inf


def _nan_action(e, fr):
    if e == 2:
        fr["action"][6, 3] = np.nan


def _truncate(path: Path) -> None:
    b = path.read_bytes()
    path.write_bytes(b[: len(b) // 2])


@pytest.fixture(scope="module")
def data(tmp_path_factory, tiny_dataset) -> dict[str, Path]:
    """Valid and broken datasets, each with norm stats for the b1 tiny config (action horizon 50)."""
    from amc_jax.data import compute_norm_stats
    from amc_jax.data.norm import STATS_FILENAME
    from amc_jax.lerobot import LeRobotDataset

    base = tmp_path_factory.mktemp("bad_data")
    good = base / "good"
    shutil.copytree(tiny_dataset, good)
    compute_norm_stats(LeRobotDataset(good)).save(good / STATS_FILENAME)  # horizon 50, as b1 tiny
    out = {"good": good}
    for name, fn in [("nan_state", _nan_state), ("huge_joint", _huge_joint), ("gripper_50", _gripper_50),
                     ("inf_wrench", _inf_wrench), ("nan_action", _nan_action)]:  # fmt: skip
        out[name] = write_tiny_dataset(base / name, fn)
        shutil.copy(good / STATS_FILENAME, out[name] / STATS_FILENAME)
    # no robot named: the norm stats' range is the bound (stats of the clean data, e.g. computed before the bad
    # frames were appended)
    out["huge_joint_no_robot"] = write_tiny_dataset(base / "huge_joint_no_robot", _huge_joint, robot_type=None)
    shutil.copy(good / STATS_FILENAME, out["huge_joint_no_robot"] / STATS_FILENAME)
    for name, edit in [
        ("bad_info", lambda d: (d / "meta/info.json").write_text('{"fps": 30, "features": ')),
        ("bad_stats_json", lambda d: (d / "meta/stats.json").write_text("not json")),
        ("trunc_data", lambda d: _truncate(d / "data/chunk-000/file-000.parquet")),
        ("trunc_episodes", lambda d: _truncate(d / "meta/episodes/chunk-000/file-000.parquet")),
        ("bad_tasks", lambda d: (d / "meta/tasks.parquet").write_bytes(b"PAR1 garbage")),
        ("no_data_file", lambda d: (d / "data/chunk-000/file-000.parquet").unlink()),
        ("no_norm_stats", lambda d: (d / STATS_FILENAME).unlink()),
        ("no_meta", lambda d: shutil.rmtree(d / "meta")),
    ]:
        d = base / name
        shutil.copytree(good, d)
        edit(d)
        out[name] = d
    return out


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A work directory holding a committed checkpoint whose config asset is the b1 tiny config (batch 8)."""
    import jax
    import jax.numpy as jnp

    from amc_jax.config import config_to_dict
    from amc_jax.config import load_config
    from amc_jax.training import optim
    from amc_jax.training import sharding as shd
    from amc_jax.training.checkpoints import Checkpointer
    from amc_jax.training.state import init_train_state

    wd = tmp_path_factory.mktemp("finished")
    cfg = load_config("configs/b1.py:tiny", ["progress=false", "tensorboard=false"])
    tx = optim.make_optimizer(0.1, {"w": True})
    mesh = shd.make_mesh(1, devices=jax.devices()[:1])
    state, _ = init_train_state(lambda r: {"w": jnp.zeros(3)}, tx, jax.random.key(0), mesh)
    ck = Checkpointer(wd / "checkpoints", async_save=False)
    ck.save(state, assets={"config": config_to_dict(dataclasses.replace(cfg, num_steps=60))})
    ck.close()
    return wd


# (id, cli, argv with {wd} {data:NAME} {run} {tmp} placeholders, exit code, fragments of the error line; None: an
# argparse usage error)
CASES = [
    # -- train: config rules (exit 2, before any data or model work)
    ("keep_checkpoints=0", "train", B1 + ["--set", "keep_checkpoints=0"], 2, ["'keep_checkpoints'", ">= 1"]),
    ("save_interval=0", "train", B1 + ["--set", "save_interval=0"], 2, ["'save_interval'"]),
    ("log_interval=0", "train", B1 + ["--set", "log_interval=0"], 2, ["'log_interval'"]),
    ("min_lr>peak_lr", "train", B1 + ["--set", "min_lr=1.0"], 2, ["'min_lr'", "peak_lr"]),
    ("peak_lr=inf", "train", B1 + ["--set", "peak_lr=inf"], 2, ["'peak_lr'", "finite"]),
    ("peak_lr=nan", "train", B1 + ["--set", "peak_lr=nan"], 2, ["'peak_lr'", "finite"]),
    ("peak_lr<0", "train", B1 + ["--set", "peak_lr=-1e-4"], 2, ["'peak_lr'", "> 0"]),
    ("warmup blamed right", "train", B1 + ["--set", "warmup_steps=100", "--set", "seed=3"], 2,
     ["'warmup_steps'", "num_steps=60"]),
    ("num_steps=0", "train", B1 + ["--set", "num_steps=0"], 2, ["'num_steps'"]),
    ("batch_size<0", "train", B1 + ["--set", "batch_size=-8"], 2, ["'batch_size'"]),
    ("ema_decay=1.5", "train", B1 + ["--set", "ema_decay=1.5"], 2, ["'ema_decay'", "[0, 1)"]),
    ("seed<0", "train", B1 + ["--set", "seed=-1"], 2, ["'seed'"]),
    ("prompt_dropout=2", "train", B1 + ["--set", "data.prompt_dropout=2"], 2, ["'data.prompt_dropout'"]),
    ("optim.b2=1", "train", B1 + ["--set", "optim.b2=1"], 2, ["'optim.b2'"]),
    ("loss.tau=0", "train", B1 + ["--set", "loss.tau=0"], 2, ["'loss.tau'"]),
    ("loss.atomic_kinds=9", "train", B1 + ["--set", "loss.atomic_kinds=9"], 2,
     ["'loss.atomic_kinds'", "not label kind codes", "1 single"]),
    ("unknown key", "train", B1 + ["--set", "num_stepz=5"], 2, ["unknown config key 'num_stepz'", "num_steps"]),
    ("not an int", "train", B1 + ["--set", "num_steps=many"], 2, ["'num_steps'", "expected int"]),
    ("missing config file", "train", ["--config", "nope.py", "--workdir", "{wd}"], 2, ["'nope.py' not found"]),
    ("unknown variant", "train", B1 + ["--set", "model_variant=huge"], 2, ["model_variant", "must be one of"]),
    ("fsdp=3", "train", B1 + ["--set", "fsdp=3"], 2, ["fsdp", "does not divide"]),
    ("token length vs model", "train", B1 + ["--set", "data.max_token_len=100"], 2, ["max_token_len", "96"]),
    # -- train: inputs (exit 1), checked before the data is opened
    ("dataset missing", "train", B1 + ["--set", "data.fake=false", "--set", "data.dataset={tmp}/nope"], 1,
     ["data.dataset", "nope does not exist"]),
    ("dataset without meta", "train", B1 + ["--set", "data.fake=false", "--set", "data.dataset={data:no_meta}"], 1,
     ["not a LeRobot dataset"]),
    ("norm stats missing", "train", B1 + ["--set", "data.fake=false", "--set", "data.dataset={data:no_norm_stats}"],
     1, ["no norm stats", "compute_norm_stats"]),
    ("init_from missing", "train", B1 + ["--set", "init_from={tmp}/no_stage"], 1, ["init_from", "does not exist"]),
    ("tokenizer missing", "train", B1 + ["--set", "data.tokenizer={tmp}/sp.model"], 1, ["data.tokenizer"]),
    ("resume, other config", "train", [a.replace("{wd}", "{run}") for a in B1] + ["--set", "batch_size=16", "--set",
                                                                                 "num_steps=100"], 2,
     ["step 0", "batch_size: 8 -> 16", "num_steps: 60 -> 100", "--allow-config-change"]),
    # -- train: the data, opened (and validated) before the model is built
    ("nan state", "train", B1 + ["--set", "data.fake=false", "--set", "data.dataset={data:nan_state}"], 1,
     ["observation.state at episode 1, frame 7", "left_joint3 = nan"]),
    ("joint 1e6 rad", "train", B1 + ["--set", "data.fake=false", "--set", "data.dataset={data:huge_joint}"], 1,
     ["episode 2, frame 3", "right_joint2 = 1e+06", "joint limits", "6 frames"]),
    ("gripper 50", "train", B1 + ["--set", "data.fake=false", "--set", "data.dataset={data:gripper_50}"], 1,
     ["episode 0, frame 4", "left_gripper = 50"]),
    ("wrench inf", "train", B1 + ["--set", "data.fake=false", "--set", "data.dataset={data:inf_wrench}"], 1,
     ["observation.wrench at episode 1, frame 5", "= inf"]),
    ("nan action", "train", B1 + ["--set", "data.fake=false", "--set", "data.dataset={data:nan_action}"], 1,
     ["action at episode 2, frame 6", "left_joint4 = nan"]),
    ("no robot: stats range", "train",
     B1 + ["--set", "data.fake=false", "--set", "data.dataset={data:huge_joint_no_robot}"], 1,
     ["episode 2, frame 3", "norm stats"]),
    ("corrupt info.json", "train", B1 + ["--set", "data.fake=false", "--set", "data.dataset={data:bad_info}"], 1,
     ["meta/info.json: corrupt JSON"]),
    ("corrupt stats.json", "train", B1 + ["--set", "data.fake=false", "--set", "data.dataset={data:bad_stats_json}"],
     1, ["meta/stats.json: corrupt JSON"]),
    ("truncated data parquet", "train",
     B1 + ["--set", "data.fake=false", "--set", "data.dataset={data:trunc_data}"], 1,
     ["data/chunk-000/file-000.parquet: unreadable parquet"]),
    ("truncated episodes parquet", "train",
     B1 + ["--set", "data.fake=false", "--set", "data.dataset={data:trunc_episodes}"], 1,
     ["meta/episodes/chunk-000/file-000.parquet: unreadable parquet"]),
    ("corrupt tasks parquet", "train", B1 + ["--set", "data.fake=false", "--set", "data.dataset={data:bad_tasks}"], 1,
     ["meta/tasks.parquet: unreadable parquet"]),
    ("data file missing", "train", B1 + ["--set", "data.fake=false", "--set", "data.dataset={data:no_data_file}"], 1,
     ["file-000.parquet is missing"]),
    ("no --workdir", "train", ["--config", "configs/b1.py:tiny"], 2, None),
    # -- compute_norm_stats
    ("norm stats: no dataset", "compute_norm_stats", ["--dataset", "{tmp}/nope"], 1, ["not a LeRobot dataset"]),
    ("norm stats: nan state", "compute_norm_stats", ["--dataset", "{data:nan_state}", "--out", "{tmp}/s.json",
                                                     "--no-progress"], 1, ["episode 1, frame 7"]),
    ("norm stats: inf wrench", "compute_norm_stats", ["--dataset", "{data:inf_wrench}", "--out", "{tmp}/s.json",
                                                      "--no-progress"], 1, ["observation.wrench at episode 1"]),
    ("norm stats: --horizon 0", "compute_norm_stats", ["--dataset", "{data:good}", "--horizon", "0"], 2, None),
    ("norm stats: corrupt info", "compute_norm_stats", ["--dataset", "{data:bad_info}"], 1, ["corrupt JSON"]),
    # -- labels (its own convention: every input error exits 2)
    ("labels: corrupt info", "labels", ["--dataset", "{data:bad_info}", "--no-progress"], 2, ["info.json"]),
    ("labels: nan state", "labels", ["--dataset", "{data:nan_state}", "--no-progress"], 2,
     ["episode 1, frame 7", "not finite"]),
    # -- eval
    ("eval: unknown protocol", "eval", ["--protocol", "speed", "--checkpoint", "x", "--dataset", "x", "--out", "x"],
     2, None),
    ("eval: no checkpoint", "eval", ["--protocol", "steering", "--checkpoint", "{tmp}/none", "--dataset",
                                     "{data:good}", "--out", "{tmp}/ev"], 1, ["does not exist"]),
    ("eval: nan state", "eval", ["--protocol", "steering", "--checkpoint", "{run}", "--dataset", "{data:nan_state}",
                                 "--out", "{tmp}/ev"], 1, ["episode 1, frame 7", "not finite"]),
    ("eval: unknown key", "eval", ["--protocol", "steering", "--checkpoint", "x", "--dataset", "x", "--out",
                                   "{tmp}/ev", "--set", "stering.num_clusters=3"], 2, ["unknown config key"]),
    # -- sim.generate, quickstart, export, param_count
    ("generate: --episodes -1", "generate", ["--out", "{tmp}/g", "--episodes", "-1"], 2, None),
    ("generate: --episodes 0", "generate", ["--out", "{tmp}/g", "--episodes", "0"], 2, None),
    ("generate: --image-size 3", "generate", ["--out", "{tmp}/g", "--image-size", "3"], 2, None),
    ("generate: out exists", "generate", ["--out", "{data:good}", "--task", "plug", "--episodes", "1", "--quiet",
                                          "--no-images"], 1, ["exists and is not empty"]),
    ("quickstart: --steps -1", "quickstart", ["--workdir", "{tmp}/qs", "--steps", "-1"], 2, None),
    ("quickstart: --steps 0", "quickstart", ["--workdir", "{tmp}/qs", "--steps", "0"], 2, None),
    ("quickstart: --set typo", "quickstart", ["--workdir", "{tmp}/qs", "--set", "zt.batch_sise=32"], 2, ["batch_sise"]),
    ("quickstart: --set no '='", "quickstart", ["--workdir", "{tmp}/qs", "--set", "zt.batch_size"], 2, ["key=value"]),
    ("quickstart: --atomic-episodes 0", "quickstart", ["--workdir", "{tmp}/qs", "--atomic-episodes", "0"], 2, None),
    ("export: no checkpoint", "export_torch", ["--checkpoint", "{tmp}/none", "--out", "{tmp}/ex"], 1, ["none"]),
    ("param_count: bad variant", "param_count", ["--variant", "huge"], 2, None),
    ("matched_budget: bad variant", "matched_budget", ["--variant", "huge", "--stage", "zt=250"], 2, None),
]  # fmt: skip


def _fill(argv, tmp_path, data, finished_run):
    out = []
    for a in argv:
        a = a.replace("{tmp}", str(tmp_path)).replace("{wd}", str(tmp_path / "wd")).replace("{run}", str(finished_run))
        if "{data:" in a:
            name = a.split("{data:")[1].split("}")[0]
            a = a.replace(f"{{data:{name}}}", str(data[name]))
        out.append(a)
    return out


def test_there_are_at_least_forty_cases():
    assert len(CASES) >= 40 and len({c[0] for c in CASES}) == len(CASES)
    assert len({c[1] for c in CASES}) >= 7  # across the CLIs


@pytest.mark.parametrize("name, cli, argv, code, fragments", CASES, ids=[c[0] for c in CASES])
def test_bad_input(name, cli, argv, code, fragments, tmp_path, data, finished_run, capsys, monkeypatch):
    args = _fill(argv, tmp_path, data, finished_run)
    if cli == "train":  # nothing past the checks may build a model
        import amc_jax.train as train_mod

        monkeypatch.setattr(train_mod, "build_model", lambda cfg: pytest.fail("the model was built"))
    rc = call(cli, args)
    err = capsys.readouterr().err
    assert rc == code, err[-3000:]
    if fragments is None:  # argparse: its own usage line
        assert "Traceback" not in err and "error:" in err
        return
    line = error_line(err)
    for f in fragments:
        assert f in line, f"{f!r} not in {line!r}"
    if cli != "labels":  # the labels CLI reports its input errors itself ("error: ...", exit 2)
        assert line.startswith(f"{cli}: error: "), line


def test_debug_flag_gives_the_traceback(tmp_path, capsys):
    with pytest.raises(Exception, match="keep_checkpoints"):
        call("train", [*_fill(B1, tmp_path, {}, None), "--set", "keep_checkpoints=0", "--debug"])


def test_a_bug_keeps_its_traceback(monkeypatch):
    """An unexpected exception type is not dressed up as a one-line input error."""
    import amc_jax.train as train_mod

    monkeypatch.setattr(train_mod, "train", lambda *a, **k: {}["embed_prefix"])
    with pytest.raises(KeyError):
        call("train", _fill(B1, Path("unused"), {}, None))


@pytest.mark.slow
def test_the_real_entry_points_print_one_line(tmp_path, sub_env, data):
    r = run_py(["-m", "amc_jax.train", *_fill(B1, tmp_path, {}, None), "--set", "keep_checkpoints=0"], sub_env)
    assert r.returncode == 2 and "'keep_checkpoints'" in error_line(r.stderr)
    assert not (tmp_path / "wd").exists()  # nothing was written
    r = run_py(["tools/compute_norm_stats.py", "--dataset", data["nan_state"], "--out", tmp_path / "s.json"], sub_env)
    assert r.returncode == 1 and "episode 1, frame 7" in error_line(r.stderr)


def test_unused_init_from_params_name_what_a_user_can_change():
    """Issue 31.6: the error suggested `allow_unused=True`, which the command line cannot set."""
    from amc_jax.training.state import _check_partial

    shapes = {"a": np.zeros(2)}
    with pytest.raises(ValueError) as e:
        _check_partial(shapes, {"a": np.zeros(2), "b/c": np.zeros(1)}, False, "init_from")
    msg = str(e.value)
    assert "allow_unused" not in msg
    assert msg.startswith("init_from: 1 parameter(s) not in the model, e.g. ['b/c']")
    assert "init_from / openpi_params" in msg and "model_variant" in msg
