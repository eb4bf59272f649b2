"""tools/export_torch.py on both checkpoint layouts: a training Checkpointer step (variant + norm stats from the
assets, --step) and a plain StandardCheckpointer params directory (--variant)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from amc_jax.paths import unflatten

torch = pytest.importorskip("torch")

pytestmark = [pytest.mark.torch, pytest.mark.slow]
TOOL = Path(__file__).resolve().parents[2] / "tools" / "export_torch.py"


@pytest.fixture(scope="module")
def tool():
    spec = importlib.util.spec_from_file_location("export_torch", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _check_export(out: Path, flat: dict):
    from safetensors.torch import load_file

    from amc_jax.export import import_tensors

    back = import_tensors({k: v.numpy() for k, v in load_file(str(out / "model.safetensors")).items()}, out)
    assert back, "nothing exported"
    for k, v in back.items():
        np.testing.assert_array_equal(v, flat[k], err_msg=k)


def test_plain_params_directory(tool, tiny_policy, tmp_path, capsys):
    import orbax.checkpoint as ocp

    _, _, flat = tiny_policy
    with ocp.StandardCheckpointer() as ck:
        ck.save(tmp_path / "params", unflatten(flat))
    with pytest.raises(SystemExit, match="--variant"):
        tool.main(["--checkpoint", str(tmp_path / "params"), "--out", str(tmp_path / "x")])
    summary = tool.main(["--checkpoint", str(tmp_path / "params"), "--out", str(tmp_path / "out"), "--variant", "tiny"])
    printed = capsys.readouterr().out
    assert f"{summary['torch_tensors']} tensors" in printed and "unmapped: 0" in printed and "float32" in printed
    _check_export(tmp_path / "out", flat)
    assert not (tmp_path / "out" / "norm_stats.json").exists()


def test_training_checkpoint_layout(tool, tiny_policy, tmp_path, capsys):
    import orbax.checkpoint as ocp

    _, _, flat = tiny_policy
    stats = {"norm_stats": {"state": {"q01": [0.0], "q99": [1.0]}}}
    handlers = {"params": ocp.StandardCheckpointHandler(), "assets": ocp.JsonCheckpointHandler()}
    mngr = ocp.CheckpointManager(tmp_path / "checkpoints", item_handlers=handlers)
    for step, scale in ((3, 1.0), (7, 2.0)):
        tree = unflatten({k: scale * v for k, v in flat.items()})
        assets = {"config": {"model_variant": "tiny"}, "norm_stats": stats}
        mngr.save(step, args=ocp.args.Composite(params=ocp.args.StandardSave(tree), assets=ocp.args.JsonSave(assets)))
    mngr.wait_until_finished()
    mngr.close()
    summary = tool.main(["--checkpoint", str(tmp_path), "--out", str(tmp_path / "out"), "--step", "3", "--dtype",
                         "bfloat16"])  # fmt: skip
    assert summary["dtype"] == "bfloat16"
    assert json.loads((tmp_path / "out" / "norm_stats.json").read_text()) == stats
    assert json.loads((tmp_path / "out" / "config.json").read_text())["model"]["variant"] == "tiny"
    tool.main(["--checkpoint", str(tmp_path / "checkpoints"), "--out", str(tmp_path / "latest")])
    _check_export(tmp_path / "latest", {k: 2.0 * v for k, v in flat.items()})  # latest step = 7
    assert "norm stats: norm_stats.json" in capsys.readouterr().out


def test_wrong_variant_is_an_error(tool, tiny_policy, tmp_path):
    import orbax.checkpoint as ocp

    _, _, flat = tiny_policy
    with ocp.StandardCheckpointer() as ck:
        ck.save(tmp_path / "params", unflatten(flat))
    with pytest.raises(SystemExit, match="does not match the 'small' AMCPolicy"):
        tool.main(["--checkpoint", str(tmp_path / "params"), "--out", str(tmp_path / "o"), "--variant", "small"])
