"""Exports that do not match the torch module fail naming the key; bad export arguments fail clearly; bfloat16."""

from __future__ import annotations

import json
import shutil

import ml_dtypes
import numpy as np
import pytest

torch = pytest.importorskip("torch")

pytestmark = pytest.mark.torch


@pytest.fixture
def export_copy(exported, tmp_path):
    d = tmp_path / "exp"
    shutil.copytree(exported[0], d)
    return d


def _rewrite(d, fn):
    from safetensors.torch import load_file
    from safetensors.torch import save_file

    t = load_file(str(d / "model.safetensors"))
    fn(t)
    save_file(t, str(d / "model.safetensors"))


def test_missing_key(export_copy):
    import amc_torch

    _rewrite(export_copy, lambda t: t.pop("expert.layers.1.xattn.o.weight"))
    with pytest.raises(amc_torch.ExportMismatchError, match=r"missing +expert\.layers\.1\.xattn\.o\.weight"):
        amc_torch.load(export_copy)


def test_unexpected_key(export_copy):
    import amc_torch

    _rewrite(export_copy, lambda t: t.__setitem__("amc.extra_head.weight", torch.zeros(3)))
    with pytest.raises(amc_torch.ExportMismatchError, match=r"unexpected +amc\.extra_head\.weight"):
        amc_torch.load(export_copy)


def test_wrong_shape(export_copy):
    import amc_torch

    _rewrite(
        export_copy,
        lambda t: t.__setitem__("llm.layers.0.attn.q.weight", t["llm.layers.0.attn.q.weight"].T.contiguous()),
    )
    with pytest.raises(amc_torch.ExportMismatchError, match=r"shape +llm\.layers\.0\.attn\.q\.weight"):
        amc_torch.load(export_copy)


def test_wrong_dtype(export_copy):
    import amc_torch

    _rewrite(export_copy, lambda t: t.__setitem__("force.adapter.w_o.weight", t["force.adapter.w_o.weight"].half()))
    with pytest.raises(amc_torch.ExportMismatchError, match=r"dtype +force\.adapter\.w_o\.weight"):
        amc_torch.load(export_copy)


def test_config_declaring_another_dtype_fails_on_every_key(export_copy):
    import amc_torch

    cfg = json.loads((export_copy / "config.json").read_text())
    cfg["dtype"] = "bfloat16"
    (export_copy / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(amc_torch.ExportMismatchError, match=r"dtype +vision\.patch_embed\.weight"):
        amc_torch.load(export_copy)


def test_config_of_another_model_fails(export_copy):
    import amc_torch

    cfg = json.loads((export_copy / "config.json").read_text())
    cfg["model"]["expert"]["mlp_dim"] *= 2
    (export_copy / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(amc_torch.ExportMismatchError, match=r"shape +expert\.layers\.0\.mlp\.down\.weight"):
        amc_torch.load(export_copy)


def test_missing_files_and_format(export_copy, tmp_path):
    import amc_torch

    with pytest.raises(FileNotFoundError, match="config.json"):
        amc_torch.load(tmp_path / "nowhere")
    cfg = json.loads((export_copy / "config.json").read_text())
    cfg["format"] = "something/else"
    (export_copy / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(amc_torch.ExportMismatchError, match="format"):
        amc_torch.load(export_copy)


def test_export_rejects_bad_arguments(tiny_policy, tmp_path):
    from amc_jax.export import KeyMapError
    from amc_jax.export import export

    model, params, flat = tiny_policy
    kw = dict(model_config=model.config, amc_config=model.amc_config, force_config=model.force_config)
    with pytest.raises(ValueError, match="float16"):
        export(params, tmp_path / "a", dtype="float16", **kw)
    with pytest.raises(ValueError, match="both amc_config and force_config"):
        export(params, tmp_path / "b", model_config=model.config, amc_config=model.amc_config)
    with pytest.raises(KeyMapError, match="amc/unknown_leaf"):
        export({**flat, "amc/unknown_leaf": np.zeros(3, np.float32)}, tmp_path / "c", **kw)


def test_bfloat16_export(tiny_policy, tmp_path):
    """bfloat16 file = round-to-nearest of the float32 values; it loads (declared bf16) and runs in float32."""
    from safetensors.torch import load_file

    import amc_torch
    from amc_jax.export import export
    from amc_jax.export import keymap

    model, params, flat = tiny_policy
    s = export(
        params,
        tmp_path,
        model_config=model.config,
        amc_config=model.amc_config,
        force_config=model.force_config,
        dtype="bfloat16",
    )
    assert s["dtype"] == "bfloat16"
    tensors = load_file(str(tmp_path / "model.safetensors"))
    assert {t.dtype for t in tensors.values()} == {torch.bfloat16}
    ref, _ = keymap.apply(flat)
    for k in ("llm.layers.1.mlp.gate.weight", "amc.codebook", "vision.patch_embed.weight"):
        want = ref[k].astype(ml_dtypes.bfloat16).astype(np.float32)
        np.testing.assert_array_equal(tensors[k].float().numpy(), want, err_msg=k)
    m = amc_torch.load(tmp_path)
    assert m.amc.codebook.dtype == torch.float32
    assert s["safetensors_bytes"] < 0.55 * (4 * s["torch_params"])


def test_load_rejects_unimplemented_compute_dtype(exported):
    import amc_torch

    with pytest.raises(ValueError, match="float32"):
        amc_torch.load(exported[0], dtype=torch.bfloat16)


def test_torch_inputs_are_checked(exported):
    import amc_torch

    m = amc_torch.load(exported[0])
    c = m.config["model"]
    s = c["siglip"]["image_size"]
    tok = torch.zeros(1, c["max_token_len"], dtype=torch.int32)
    masks = {k: torch.ones(1, dtype=torch.bool) for k in c["camera_names"]}
    noise = torch.zeros(1, c["action_horizon"], c["action_dim"])
    imgs = {k: torch.zeros(1, s, s, 3) for k in c["camera_names"]}
    with pytest.raises(ValueError, match="SigLIP expects images"):
        m.encode({k: torch.zeros(1, s + 1, s, 3) for k in imgs}, masks, tok, tok == 0)
    with pytest.raises(KeyError, match="lacks cameras"):
        m.encode({}, masks, tok, tok == 0)
    with pytest.raises(ValueError, match="noise must be"):
        m.sample_actions(imgs, masks, tok, tok == 0, noise[:, :3])
    with pytest.raises(ValueError, match="rtc_prefix needs rtc_offset"):
        m.sample_actions(imgs, masks, tok, tok == 0, noise, rtc_prefix=noise)
    pre = m.encode(imgs, masks, tok, tok == 0)
    with pytest.raises(ValueError, match="num_steps"):
        m.denoise(pre, None, noise, num_steps=0)
    with pytest.raises(ValueError, match="wrench_slow"):
        f = m.config["force"]
        z = torch.zeros(1, 2, f["latent_dim"])
        m.force.correct(z, torch.zeros(1, 2, 7, f["channels"]), torch.zeros(1, 2, 40, f["channels"]),
                        torch.ones(1, 2, 40, dtype=torch.bool), 0)  # fmt: skip


def test_safetensors_writer_checks_streamed_tensors(tmp_path):
    from safetensors.numpy import load_file

    from amc_jax.export.safetensors_io import save_file
    from amc_jax.export.safetensors_io import save_streaming

    a = {"b.w": np.arange(6, dtype=np.float32).reshape(2, 3), "a.x": np.ones(1, np.int32)}
    n = save_file(a, tmp_path / "m.safetensors", {"k": "v"})
    assert n == (tmp_path / "m.safetensors").stat().st_size
    back = load_file(str(tmp_path / "m.safetensors"))
    assert set(back) == set(a) and all(np.array_equal(back[k], a[k]) for k in a)
    with pytest.raises(ValueError, match="'b.w'"):
        save_streaming({"b.w": ((3, 2), np.float32)}, lambda k: a[k], tmp_path / "bad.safetensors")
    with pytest.raises(TypeError, match="'c'"):
        save_file({"c": np.zeros(2, np.complex64)}, tmp_path / "bad2.safetensors")
