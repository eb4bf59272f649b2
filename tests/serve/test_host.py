"""The backend-neutral host side on a recording stub backend (no model compute): loading from the checkpoint alone
(14-D robot, its own camera names), observation assembly against `InferencePolicy.observation`, request checks, the
120 Hz framing in every sending mode against `WrenchHistory`, and the RTC cycle's bookkeeping (z_exec from the fixed
z_M, offsets, frames of the executed steps)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from amc_jax.data.image import resize_with_pad
from amc_jax.eval.policy import WrenchHistory
from amc_jax.serve.host import RequestError
from amc_jax.serve.host import Session
from amc_jax.serve.server import ServeConfig
from amc_jax.serve.server import build
from tests.serve.conftest import Stub
from tests.serve.conftest import sim_like_obs


@pytest.fixture(scope="module")
def amc(amc_checkpoint):
    spec, _, stats, tok = build(str(amc_checkpoint), ServeConfig(xla_opt_level=0))
    return spec, stats, tok


def session(amc, **kw):
    spec, stats, tok = amc
    spec = dataclasses.replace(spec, **kw) if kw else spec
    stub = Stub(spec.horizon, spec.model_action_dim)
    return Session(spec, stub, stats, tok), stub


def test_robot14_loads_from_the_checkpoint_alone(robot14_checkpoint):
    """The issue's failure (`norm stats 'state' width 14 != state_dim 16`) is gone in eval and serve, without any
    dataset path; the training camera map names the request's cameras; an unmapped slot is always masked."""
    from amc_jax.eval.cli import EvalConfig
    from amc_jax.eval.cli import load_policy

    pol, cfg = load_policy(str(robot14_checkpoint), None, EvalConfig(xla_opt_level=0))
    assert pol.cfg.state_dim == 14 and cfg.data.dataset is None
    spec, _, stats, tok = build(str(robot14_checkpoint), ServeConfig(optional_cameras=("observation.images.wrist",)))
    assert spec.state_dim == 14 and not spec.use_force  # its data had no wrench: no force input
    assert spec.cameras == (("observation.images.top", "base_0_rgb"), ("observation.images.wrist", "right_wrist_0_rgb"))
    md = spec.metadata()
    assert md["action_dim"] == 14 and md["cameras"] == ["observation.images.top", "observation.images.wrist"]
    stub = Stub()
    s = Session(spec, stub, stats, tok)
    rng = np.random.default_rng(0)
    top, wrist = (rng.integers(0, 256, (20, 30, 3), dtype=np.uint8) for _ in range(2))
    state = rng.uniform(-1, 1, 14).astype(np.float32)
    out = s.handle({"prompt": "pick", "observation.state": state, "observation.images.top": top,
                    "observation.images.wrist": wrist})  # fmt: skip
    assert out["actions"].shape == (50, 14)
    batch = stub.calls[0][1]
    assert {k: bool(v[0]) for k, v in batch["image_mask"].items()} == {
        "base_0_rgb": True, "left_wrist_0_rgb": False, "right_wrist_0_rgb": True}  # fmt: skip
    np.testing.assert_array_equal(batch["image"]["base_0_rgb"][0], resize_with_pad(top, (32, 32)))
    np.testing.assert_array_equal(batch["image"]["right_wrist_0_rgb"][0], resize_with_pad(wrist, (32, 32)))
    # the optional camera omitted: zero image, mask False (as training masks a missing camera)
    s.handle({"prompt": "pick", "observation.state": state, "observation.images.top": top})
    batch = stub.calls[-3][1]
    assert not batch["image_mask"]["right_wrist_0_rgb"][0] and not batch["image"]["right_wrist_0_rgb"].any()
    with pytest.raises(RequestError, match=r"missing camera 'observation.images.top'"):
        s.handle({"prompt": "pick", "observation.state": state, "observation.images.wrist": wrist})
    with pytest.raises(RequestError, match=r"shape \(14,\).*got \(16,\)"):
        s.handle({"prompt": "pick", "observation.state": np.zeros(16, np.float32), "observation.images.top": top})
    with pytest.raises(RequestError, match="unknown fields.*observation.images.base"):
        s.handle({"prompt": "p", "observation.state": state, "observation.images.top": top,
                  "observation.images.base": top})  # fmt: skip


def test_observation_equals_the_in_process_policy(amc, amc_checkpoint):
    """Camera keys renamed through the camera map, the state normalized and tokenized: the same batch as
    `InferencePolicy.observation` on the simulator's camera names."""
    from amc_jax.eval.cli import EvalConfig
    from amc_jax.eval.cli import load_policy
    from amc_jax.nn.pi05 import Observation

    s, stub = session(amc)
    o = sim_like_obs(np.random.default_rng(1))
    s.handle(o)
    got = stub.calls[0][1]
    pol, _ = load_policy(str(amc_checkpoint), None, EvalConfig(xla_opt_level=0))
    sim = {"state": o["observation.state"], "images": {k.split(".")[-1]: v for k, v in o.items() if "images" in k}}
    want, _ = pol.observation([sim], [o["prompt"]])
    got = Observation.from_batch(got)
    for slot in want.images:
        np.testing.assert_array_equal(np.asarray(got.images[slot]), np.asarray(want.images[slot]))
        np.testing.assert_array_equal(np.asarray(got.image_masks[slot]), np.asarray(want.image_masks[slot]))
    for f in ("state", "tokenized_prompt", "tokenized_prompt_mask"):
        np.testing.assert_array_equal(np.asarray(getattr(got, f)), np.asarray(getattr(want, f)))


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda o: o.pop("observation.images.left_wrist"), "missing camera 'observation.images.left_wrist'"),
        (lambda o: o.update({"observation.images.top": o["observation.images.base"]}), "unknown fields"),
        (lambda o: o.update({"observation.state": np.zeros(14, np.float32)}), r"shape \(16,\).*got \(14,\)"),
        (lambda o: o.update({"observation.state": np.zeros(16, np.int64)}), "float array.*int64"),
        (lambda o: o.update({"observation.images.base": np.zeros((8, 8, 3), np.float32)}), "uint8.*float32"),
        (lambda o: o.update({"observation.images.base": np.zeros((3, 8, 8), np.uint8)}), "channels first"),
        (lambda o: o["observation.state"].__setitem__(3, np.nan), r"non-finite.*\[\[3\]\]"),
        (lambda o: o.update({"observation.wrench": np.full((4, 2, 6), np.inf, np.float32)}), "non-finite"),
        (lambda o: o.update({"observation.wrench": np.zeros((4, 6), np.float32)}), r"\(k, 2, 6\)"),
        (lambda o: o.update({"observation.wrench": np.zeros((3, 2, 6), np.float32)}), "whole 30 Hz frames"),
        (lambda o: o.update({"prompt": "move the right arm up " * 30}), "prompt too long.*budget is 96"),
        (lambda o: o.update({"prompt": 3}), "'prompt' \\(str\\)"),
        (lambda o: o.update({"noise": np.zeros((50, 16), np.float32)}), r"'noise' must be \(50, 32\)"),
        (lambda o: o.update({"rtc_offset": 10}), "not allowed in an RTC update"),
    ],
)
def test_bad_chunk_requests(amc, change, match):
    s, stub = session(amc)
    o = sim_like_obs(np.random.default_rng(2))
    change(o)
    with pytest.raises(RequestError, match=match):
        s.handle(o)
    assert not stub.calls and s.history.wrench == [] and s._cycle is None  # nothing changed


def test_rtc_cycle_uses_the_fixed_z_m(amc):
    """Each update recomputes z from the horizon's z_M (the stub's encode counter), never from the previous z; the
    executed prefix is the committed chunk; offsets must increase and need the executed frames."""
    s, stub = session(amc)
    rng = np.random.default_rng(3)
    o = sim_like_obs(rng)
    w = rng.normal(0, 5, (4, 2, 6)).astype(np.float32)
    first = s.handle({**o, "observation.wrench": w})
    assert first["anchor_frame"] == 0 and first["rtc_offset"] == 0
    with pytest.raises(RequestError, match="needs 10 frames after the horizon's anchor frame; the session has 3"):
        s.handle({"rtc_offset": 10, "observation.wrench": np.tile(w, (3, 1, 1))})
    chunks = [first["actions"]]
    for off in (10, 20):
        chunks.append(s.handle({"rtc_offset": off, "observation.wrench": np.tile(w, (10, 1, 1))})["actions"])
        np.testing.assert_array_equal(chunks[-1][:off], chunks[-2][:off])
    conds = [c for c in stub.calls if c[0] == "condition"]
    assert [c[3] for c in conds] == [0, 10, 20] and all((c[1] == 1.0).all() for c in conds)  # z_M of encode #1
    assert [c[1].mean() for c in stub.calls if c[0] == "denoise"] == [1.0, 11.0, 21.0]
    with pytest.raises(RequestError, match="must increase"):
        s.handle({"rtc_offset": 10})
    with pytest.raises(RequestError, match=r"one of \[10, 20, 30, 40\]"):
        s.handle({"rtc_offset": 15})
    # the fast window at offset 20 holds frames 11..20 after the anchor (frame 0), all valid
    force = conds[2][2]
    assert force[2].all() and force[1].shape == (1, 2, 40, 22)
    s.handle({**o, "reset": True})  # a new episode: history cleared, no RTC update before the next chunk
    assert s._frames == 0
    with pytest.raises(RequestError, match="needs the wrench"):
        s.handle({"rtc_offset": 10})


def _frames(rng, n, sd=16):
    return rng.normal(0, 5, (n, 4, 2, 6)).astype(np.float32), rng.uniform(-1, 1, (n, sd)).astype(np.float32)


def test_wrench_modes_build_the_same_history(amc):
    """Per observation, one 120 Hz sample per message, or a batch with per-sample states: the same frames and the
    same windows as the in-process `WrenchHistory`; the trimmed history of a long episode cuts the same windows."""
    rng = np.random.default_rng(4)
    n = 75
    w, st = _frames(rng, n)
    ref = WrenchHistory()
    for j in range(n):
        ref.append({"wrench": w[j], "state": st[j]})
    sessions = []
    a, _ = session(amc)  # mode 1: four samples + the state with each observation
    for j in range(n):
        a.handle({"observation.wrench": w[j], "observation.state": st[j]})
    b, _ = session(amc)  # mode 2: one sample per message, the state with each (ack off)
    for j in range(n):
        for k in range(4):
            b.handle({"observation.wrench": w[j, k][None], "observation.state": st[j], "ack": False})
    c, _ = session(amc)  # one batch, a state per sample
    c.handle({"observation.wrench": w.reshape(-1, 2, 6), "wrench_state": np.repeat(st, 4, axis=0)})
    sessions = [a, b, c]
    for s in sessions:
        assert s._frames == n and len(s.history) == s.spec.slow_frames  # trimmed: nothing reaches further back
        x, y = s.history.windows(len(s.history) - 1, 0), ref.windows(n - 1, 0)
        for u, v in zip(x, y):
            np.testing.assert_array_equal(u, v)
    with pytest.raises(RequestError, match="need the robot state"):
        session(amc)[0].handle({"observation.wrench": w[0]})
    with pytest.raises(RequestError, match=r"'wrench_state' must be \(4, 16\)"):
        session(amc)[0].handle({"observation.wrench": w[0], "wrench_state": st[:2]})


def test_chunk_and_updates_match_the_in_process_windows(amc):
    """A served horizon over a long episode asks the backend for exactly the windows `RTCRunner` would cut."""
    from amc_jax.eval.policy import force_arrays

    s, stub = session(amc)
    sp = s.spec
    rng = np.random.default_rng(5)
    w, st = _frames(rng, 60)
    ref = WrenchHistory()
    o = sim_like_obs(rng)
    for j in range(40):
        ref.append({"wrench": w[j], "state": st[j]})
        s.handle({"observation.wrench": w[j], "observation.state": st[j]})
    s.handle(o)  # anchor: frame 39
    for j in range(40, 50):
        ref.append({"wrench": w[j], "state": st[j]})
    s.handle({"rtc_offset": 10, "observation.wrench": w[40:50].reshape(-1, 2, 6),
              "wrench_state": np.repeat(st[40:50], 4, axis=0)})  # fmt: skip
    conds = [c for c in stub.calls if c[0] == "condition"]
    for call, off in zip(conds, (0, 10)):
        want = force_arrays([ref.windows(39, off, 120, 40, True)], s.stats, normalize_wrench=sp.normalize_wrench,
                            slow_samples=120, fast_samples=40, channels=22)  # fmt: skip
        for u, v in zip(call[2], want):
            np.testing.assert_array_equal(u, v)


def test_rtc_update_before_a_chunk_and_offset_zero_say_what_to_send(amc):
    """An RTC update before any chunk is told to request a chunk first (not that the state is missing); offset 0
    alone is explained as the chunk request; the metadata lists the offsets an update may send."""
    s, stub = session(amc)
    w = np.zeros((40, 2, 6), np.float32)
    with pytest.raises(RequestError, match="before any chunk request in this session: request a chunk first"):
        s.handle({"rtc_offset": 10, "observation.wrench": w})
    with pytest.raises(RequestError, match="request a chunk first"):
        s.handle({"rtc_offset": 10})
    for msg in ({"rtc_offset": 0}, {"rtc_offset": 0, "observation.wrench": w[:4]}):
        with pytest.raises(RequestError, match=r"rtc_offset 0 is the chunk request itself.*\[10, 20, 30, 40\]"):
            s.handle(msg)
    assert not stub.calls and s._cycle is None
    md = s.spec.metadata()
    assert md["rtc_offsets"] == [0, 10, 20, 30, 40] and md["rtc_update_offsets"] == [10, 20, 30, 40]
    o = sim_like_obs(np.random.default_rng(2))
    assert s.handle({**o, "rtc_offset": 0})["rtc_offset"] == 0  # offset 0 with the chunk fields: a chunk
