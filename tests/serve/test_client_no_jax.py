"""The serving client imports no JAX (issue 30): `amc_jax.serve.client` and everything it imports load in a
subprocess whose import system refuses jax / jaxlib / flax / optax / orbax / chex, and there, without a server, a
`RemoteRunner` over a connected client builds its chunk, update and streamed wrench messages as the wire carries
them (cameras renamed to the checkpoint's keys, the horizon's noise, the frames since the last message, the reset)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import sys

BLOCKED = ("jax", "jaxlib", "flax", "optax", "orbax", "chex")


class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name} is blocked: the client must import no JAX")


sys.meta_path.insert(0, Block())
import numpy as np

from amc_jax.serve import wire
from amc_jax.serve.client import RemoteRunner


class Connected:
    # what RemoteRunner reads of a PolicyClient; every message goes through the wire codec as the socket sends it
    def __init__(self, metadata):
        self.metadata, self.sent, self.streamed = metadata, [], []

    def infer(self, msg, timeout=None):
        self.sent.append(wire.decode(wire.encode(msg)))
        return {"actions": np.zeros((50, 16), np.float32), "rtc_offset": msg.get("rtc_offset", 0)}

    def send(self, msg):
        self.streamed.append(wire.decode(wire.encode({**msg, "ack": False})))

    def close(self):
        pass


md = {"rtc_offsets": [0, 10, 20, 30, 40], "action_horizon": 50, "model_action_dim": 32,
      "state_key": "observation.state", "wrench_key": "observation.wrench",
      "camera_slots": {"observation.images.top": "base_0_rgb", "observation.images.wrist": "right_wrist_0_rgb"}}
rng = np.random.default_rng(0)


def frame():
    w = rng.normal(0, 5, (4, 2, 6)).astype(np.float32)
    return {"wrench": w, "state": rng.uniform(-1, 1, 16).astype(np.float32)}


img = {n: rng.integers(0, 256, (8, 8, 3), dtype=np.uint8) for n in ("base", "left_wrist", "right_wrist")}
obs = {"state": rng.uniform(-1, 1, 16).astype(np.float32), "images": img}
noise = rng.standard_normal((1, 50, 32)).astype(np.float32)

# mode 1: the wrench frames since the last message ride with each request
runner = RemoteRunner(Connected(md))
assert runner.offsets == (0, 10, 20, 30, 40) and runner.policy.horizon == 50
h = runner.new_history()
f0 = frame()
h.append(f0)
out = runner.start(obs, "pick the fruit", h, noise=noise)
assert out.shape == (50, 16)
m = runner.client.sent[-1]
assert m["reset"] is True and m["prompt"] == "pick the fruit"
cams = sorted(k for k in m if k.startswith("observation.images"))
assert cams == ["observation.images.top", "observation.images.wrist"]  # left_wrist is no camera of the checkpoint
np.testing.assert_array_equal(m["observation.images.top"], img["base"])  # the simulator's base view, renamed
np.testing.assert_array_equal(m["observation.images.wrist"], img["right_wrist"])
np.testing.assert_array_equal(m["noise"], noise[0])
np.testing.assert_array_equal(m["observation.wrench"], f0["wrench"])
np.testing.assert_array_equal(m["wrench_state"], np.repeat(f0["state"][None], 4, 0))
frames = [frame() for _ in range(10)]
for f in frames:
    h.append(f)
runner.update(10, h)
m = runner.client.sent[-1]
assert set(m) == {"rtc_offset", "observation.wrench", "wrench_state"} and m["rtc_offset"] == 10
np.testing.assert_array_equal(m["observation.wrench"], np.concatenate([f["wrench"] for f in frames]))
runner.update(20, h)  # nothing recorded since: no wrench fields
assert runner.client.sent[-1] == {"rtc_offset": 20}

# mode 2: every frame streams as four unacknowledged 120 Hz samples; the requests carry none
stream = RemoteRunner(Connected(md), stream_wrench=True)
h = stream.new_history()
for f in (frame(), frame()):
    h.append(f)
s = stream.client.streamed
assert len(s) == 8 and s[0]["reset"] is True and not any("reset" in x for x in s[1:])
assert all(x["ack"] is False and x["observation.wrench"].shape == (1, 2, 6) for x in s)
stream.start(obs, "pick", h, noise=noise)
assert "observation.wrench" not in stream.client.sent[-1] and "reset" not in stream.client.sent[-1]

loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
assert not loaded, loaded
print("client ok without jax")
"""


def test_client_imports_and_packs_messages_without_jax():
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "client ok without jax" in out.stdout
