"""amc_torch imports no JAX: loaded and run in a subprocess where importing jax (or amc_jax) fails."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytest.importorskip("torch")

pytestmark = [pytest.mark.torch, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]


def test_amc_torch_runs_without_jax(exported):
    code = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(REPO)!r})
        for name in ("jax", "jaxlib", "flax", "amc_jax"):
            sys.modules[name] = None  # poisoned: `import jax` raises ImportError
        try:
            import jax  # noqa: F401
        except ImportError:
            pass
        else:
            raise SystemExit("poisoning failed")
        import torch
        import amc_torch
        m = amc_torch.load({str(exported[0])!r})
        c = m.config["model"]
        s, b = c["siglip"]["image_size"], 1
        imgs = {{k: torch.zeros(b, s, s, 3) for k in c["camera_names"]}}
        masks = {{k: torch.ones(b, dtype=torch.bool) for k in c["camera_names"]}}
        tok = torch.zeros(b, c["max_token_len"], dtype=torch.int32)
        a = m.sample_actions(imgs, masks, tok, tok == 0, torch.randn(b, c["action_horizon"], c["action_dim"]),
                             num_steps=2)
        assert torch.isfinite(a).all()
        bad = sorted(k for k in sys.modules if k.split(".")[0] in ("jax", "jaxlib", "flax", "amc_jax")
                     and sys.modules[k] is not None)
        assert not bad, bad
        assert m.norm_stats == {{"norm_stats": {{"state": {{"mean": [0.0]}}}}}}
        print("OK", tuple(a.shape))
        """
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="/")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "OK (1, 50, 32)" in r.stdout
