"""The runtime's RTC session (`amc_jax.runtime.session`) on a recording stub backend: the one cycle that the
in-process runner and the policy server both run (a chunk at offset 0, suffix regenerations at increasing offsets
from the horizon's fixed z_M and noise, the executed prefix clamped), its force inputs (the history's windows, the
zero history without wrench, none without force input), and the layering it brings: `RTCRunner` and the serving
host's `Session` are this session, and the host imports nothing of the JAX evaluation."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from amc_jax.conventions import fast_window_valid
from amc_jax.data.norm import NormStats
from amc_jax.runtime.history import WrenchHistory
from amc_jax.runtime.inputs import force_arrays
from amc_jax.runtime.session import Session
from amc_jax.runtime.session import SessionSpec
from amc_jax.tokenizer import PaligemmaTokenizer
from tests.eval.conftest import _stats
from tests.eval.conftest import fake_obs
from tests.serve.conftest import Stub

REPO = Path(__file__).resolve().parents[2]
SPEC = SessionSpec(state_dim=16, model_action_dim=32, horizon=50, image_size=16, rtc_offsets=(0, 10, 20, 30, 40),
                   action_mode="absolute", use_force=True, normalize_wrench=True, slow_samples=120, fast_samples=40,
                   channels=22)  # fmt: skip


@pytest.fixture(scope="module")
def parts():
    stats = NormStats({"state": _stats(16, -1.5, 1.5), "actions": _stats(16, -0.3, 0.3),
                       "wrench": _stats(6, -20.0, 20.0)})  # fmt: skip
    return stats, PaligemmaTokenizer(max_len=96)


def _history(rng, n):
    h = WrenchHistory()
    for _ in range(n):
        h.append(fake_obs(rng, size=8))
    return h


def test_the_cycle_over_a_backend(parts):
    stats, tok = parts
    stub = Stub()
    s = Session(SPEC, stub, stats, tok)
    with pytest.raises(RuntimeError, match="before start"):
        s.rtc_update(10)
    rng = np.random.default_rng(0)
    hist = _history(rng, 5)  # anchor: frame 4
    noise = rng.standard_normal((1, 50, 32)).astype(np.float32)
    first, timing = s.chunk(fake_obs(rng, size=8), "move the right arm up", noise, hist, anchor=4)
    assert first.shape == (50, 16) and first.dtype == np.float32
    assert set(timing) == {"assemble_ms", "encode_ms", "force_ms", "denoise_ms"}
    outs = [first]
    for off in (10, 20):
        for _ in range(10):
            hist.append(fake_obs(rng, size=8))
        out, timing = s.rtc_update(off, hist)
        assert set(timing) == {"force_ms", "denoise_ms"}  # the prefix is the horizon's: no encode
        np.testing.assert_array_equal(out[:off], outs[-1][:off])  # the executed prefix, bit for bit
        np.testing.assert_array_equal(s.committed[:, :off], np.asarray(s._cycle["chunk"])[:, :off])
        outs.append(out)
    conds = [c for c in stub.calls if c[0] == "condition"]
    assert [c[3] for c in conds] == [0, 10, 20] and all((c[1] == 1.0).all() for c in conds)  # the fixed z_M
    assert [c[1].mean() for c in stub.calls if c[0] == "denoise"] == [1.0, 11.0, 21.0]
    np.testing.assert_array_equal(s._cycle["noise"], noise)  # the horizon's noise, reused
    for call, off in zip(conds, (0, 10, 20)):  # the windows of the anchor, cut and normalized as in training
        want = force_arrays([hist.windows(4, off, 120, 40, True)], stats, normalize_wrench=True, slow_samples=120,
                            fast_samples=40, channels=22)  # fmt: skip
        for u, v in zip(call[2], want):
            np.testing.assert_array_equal(u, v)
    with pytest.raises(ValueError, match=r"one of \[10, 20, 30, 40\], got 15"):
        s.rtc_update(15, hist)
    with pytest.raises(ValueError, match="must increase within a horizon: 20 -> 10"):
        s.rtc_update(10, hist)


def test_force_inputs_without_wrench_and_without_force(parts):
    """No wrench at all (anchor None): the zero history with the offset's fast validity, as the in-process policy
    without force windows; no force input: None, the history never read."""
    stats, tok = parts
    s = Session(SPEC, Stub(), stats, tok)
    for off in (0, 10):
        slow, fast, valid = s.force(None, None, off)
        assert not slow.any() and not fast.any() and slow.shape == (1, 2, 120, 22) and fast.shape == (1, 2, 40, 22)
        np.testing.assert_array_equal(valid, np.broadcast_to(fast_window_valid(off, 40), (1, 2, 40)))
    off = Session(dataclasses.replace(SPEC, use_force=False), Stub(), stats, tok)
    assert off.force(None, 3, 10) is None  # an anchor without a history: never cut


def test_runner_and_host_are_the_runtime_session():
    """The RTC cycle is written once: neither the in-process runner nor the serving host redefines it."""
    from amc_jax.eval.policy import RTCRunner
    from amc_jax.serve.host import HostSpec
    from amc_jax.serve.host import Session as HostSession

    for cls in (RTCRunner, HostSession):
        assert issubclass(cls, Session)
        for name in ("chunk", "rtc_update", "check_update", "force", "inputs", "actions"):
            assert getattr(cls, name) is getattr(Session, name), f"{cls.__name__}.{name} redefines the cycle"
    assert issubclass(HostSpec, SessionSpec)


def test_the_serving_host_imports_no_jax_evaluation():
    """The backend-neutral host and the torch backend import nothing of `amc_jax.eval` (the JAX policy)."""
    code = ("import sys, amc_jax.serve.host, amc_jax.serve.backend_torch; "
            "print(sorted(m for m in sys.modules if m.startswith('amc_jax.eval')))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
