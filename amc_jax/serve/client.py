"""Clients of the policy server: a minimal synchronous `PolicyClient`, and `RemoteRunner`, the in-process
`RTCRunner`'s interface over the socket, so the built-in simulator's closed loop (`amc_jax.eval.closed_loop`)
drives a served checkpoint unchanged (`python -m amc_jax.serve.sim_robot --server ws://HOST:PORT`).

RemoteRunner sends, per horizon, a chunk request (prompt, state, the cameras renamed from the simulator's names to
the checkpoint's camera keys, the horizon's noise, and the wrench frames recorded since its last message) and at each
RTC offset an update (rtc_offset + the wrench frames of the executed steps). With `stream_wrench=True` every frame
is sent as it is recorded instead, as four 120 Hz samples in four unacknowledged messages (the "in between" mode).

The client imports no JAX (numpy, msgpack, websockets and the numpy wrench history of `amc_jax.runtime.history`),
so a robot computer runs it without the model stack; `tests/serve/test_client_no_jax.py` imports it with JAX
blocked. Only `RemoteRunner.policy.noise` (the closed loop's noise draw, `jax.random` so that a served episode
equals the in-process one) imports JAX, when it is called.

Axis legend: H horizon, A model action width, S state dims, arm axis 2 = [right, left].
"""

from __future__ import annotations

import numpy as np
from websockets.sync.client import connect

from amc_jax.conventions import CAMERA_ALIASES
from amc_jax.runtime.history import WrenchHistory
from amc_jax.serve import wire

__all__ = ["PolicyClient", "RemoteRunner", "ServerError"]


class ServerError(RuntimeError):
    """The server refused a request (its text reply)."""


class PolicyClient:
    """`infer(msg) -> reply dict` over one websocket connection; `metadata` is the server's greeting."""

    def __init__(self, uri: str, *, open_timeout: float = 30.0, max_size: int | None = None):
        self.ws = connect(uri, compression=None, max_size=max_size, open_timeout=open_timeout)
        self.metadata = wire.decode(self.ws.recv())

    def infer(self, msg: dict, timeout: float | None = None) -> dict:
        self.ws.send(wire.encode(msg))
        reply = self.ws.recv(timeout)
        if isinstance(reply, str):
            raise ServerError(reply)
        return wire.decode(reply)

    def send(self, msg: dict) -> None:
        """A message without reply (wrench samples with ack=False)."""
        self.ws.send(wire.encode({**msg, "ack": False}))

    def close(self) -> None:
        self.ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _RemotePolicy:
    """What the closed loop reads from `runner.policy`: the horizon and the noise draw of `InferencePolicy`."""

    def __init__(self, horizon: int, action_dim: int):
        self.horizon, self.action_dim = horizon, action_dim

    def noise(self, rng, batch: int = 1):
        """`InferencePolicy.noise`: the same draw from the same key, so a served episode equals the in-process one.
        JAX is imported here, not with the module: only the simulator's closed loop (which runs JAX) calls it."""
        import jax
        import jax.numpy as jnp

        return jax.random.normal(rng, (batch, self.horizon, self.action_dim), jnp.float32)


class _StreamingHistory(WrenchHistory):
    """A WrenchHistory that sends each frame's four 120 Hz samples as they are recorded (unacknowledged)."""

    def __init__(self, runner: RemoteRunner):
        super().__init__()
        self.runner = runner

    def append(self, obs: dict) -> None:
        super().append(obs)
        r, st = self.runner, self.states[-1]
        for k, sample in enumerate(self.wrench[-1]):
            msg = {r.wrench_key: sample[None], r.state_key: st}
            if r._reset and len(self) == 1 and k == 0:
                msg["reset"] = True
            r.client.send(msg)
        r._reset = False
        r._sent = len(self)


class RemoteRunner:
    """`RTCRunner.start / update / new_history` and `.policy`, `.offsets` against a policy server."""

    def __init__(self, server: str | PolicyClient, *, stream_wrench: bool = False, timeout: float | None = 600.0):
        """server: the address ws://HOST:PORT, or a connected client (anything with PolicyClient's `metadata`,
        `infer` and `send`)."""
        self.client = PolicyClient(server) if isinstance(server, str) else server
        md = self.client.metadata
        self.metadata = md
        self.offsets = tuple(int(o) for o in md["rtc_offsets"])
        self.policy = _RemotePolicy(int(md["action_horizon"]), int(md["model_action_dim"]))
        self.state_key, self.wrench_key = md["state_key"], md["wrench_key"]
        self.camera_slots = dict(md["camera_slots"])  # request key -> model slot
        self.stream_wrench, self.timeout = stream_wrench, timeout
        self._history: WrenchHistory | None = None
        self._sent, self._reset = 0, True
        self.replies: list[dict] = []  # every reply (timings, anchors) for inspection

    def new_history(self) -> WrenchHistory:
        """A new episode: the next message resets the server session."""
        self._history = _StreamingHistory(self) if self.stream_wrench else WrenchHistory()
        self._sent, self._reset = 0, True
        return self._history

    def _wrench_fields(self, history: WrenchHistory | None) -> dict:
        if history is None or self.stream_wrench:
            return {}
        if history is not self._history:
            raise ValueError("RemoteRunner: pass the history from new_history() (one per episode)")
        new = slice(self._sent, len(history))
        self._sent = len(history)
        if new.start == new.stop:
            return {}
        w = np.stack(history.wrench[new]).astype(np.float32)  # (F, 4, 2, 6)
        s = np.stack(history.states[new]).astype(np.float32)  # (F, S): a frame's state for its 4 samples
        return {self.wrench_key: w.reshape(-1, 2, 6), "wrench_state": np.repeat(s, w.shape[1], axis=0)}

    def _images(self, obs: dict) -> dict:
        """The simulator's cameras under the checkpoint's camera keys (via the model slot both map to)."""
        slots = {CAMERA_ALIASES[n]: img for n, img in (obs.get("images") or {}).items() if n in CAMERA_ALIASES}
        return {key: np.asarray(slots[slot], np.uint8) for key, slot in self.camera_slots.items() if slot in slots}

    def _infer(self, msg: dict) -> np.ndarray:
        reply = self.client.infer(msg, self.timeout)
        self.replies.append({k: v for k, v in reply.items() if k != "actions"})
        return np.asarray(reply["actions"])

    def start(self, obs_dict: dict, prompt: str, history: WrenchHistory | None = None, *, noise=None, rng=None):
        if noise is None:
            if rng is None:
                raise ValueError("start needs noise or rng")
            noise = self.policy.noise(rng, 1)
        msg = {"prompt": str(prompt), self.state_key: np.asarray(obs_dict["state"], np.float32),
               **self._images(obs_dict), "noise": np.asarray(noise, np.float32).reshape(self.policy.horizon, -1),
               **self._wrench_fields(history)}  # fmt: skip
        if self._reset:
            msg["reset"] = True
            self._reset = False
        return self._infer(msg)

    def update(self, offset: int, history: WrenchHistory | None = None) -> np.ndarray:
        return self._infer({"rtc_offset": int(offset), **self._wrench_fields(history)})

    def close(self) -> None:
        self.client.close()
