"""The host side of serving, shared by every backend: request checks, the 120 Hz wrench framing, and the reply; the
RTC cycle itself is the runtime's (`amc_jax.runtime.session.Session`, which this `Session` extends), the same one
the in-process `RTCRunner` runs.

One `Session` per client connection (sessions share nothing but the backend). A session sees three kinds of
request (message fields: `amc_jax/serve/__init__.py`):

  chunk     prompt + state + the cameras [+ wrench samples, noise, reset]: a new 50-step horizon (the runtime's
            `chunk`: the VLM prefix ONCE, z_M, z_exec(0) from z_M and the slow window, the whole chunk at offset 0).
  update    rtc_offset = i (one of the checkpoint's offsets > 0) [+ the wrench samples of the executed steps]: the
            runtime's `rtc_update(i)`: the suffix h >= i regenerated over the SAME prefix with z_exec(i) from the
            horizon's fixed z_M and the newest fast window; the executed prefix h < i clamped to the committed
            chunk (bit-identical), the initial noise the horizon's.
  wrench    wrench samples only (sent between observations, e.g. at 120 Hz): appended to the history.

Wrench history: 120 Hz samples (k, 2, 6) oldest first, arm axis [right, left], [fx fy fz tx ty tz] in the sensor
frame, are grouped into 30 Hz frames of 4 (the dataset's `observation.wrench` layout); a frame's state is the robot
state sent with its newest sample (`wrench_state` per sample, else the message's state, else the last state seen).
At a chunk or update request the samples must fill whole frames. Frame f of the session is the f-th complete frame
(anchors are numbered so; the history keeps only the newest frames, `_history_index` maps one to the other); a
chunk request anchors its horizon at the newest frame; the windows are cut by `amc_jax.runtime.history.
WrenchHistory` exactly as the training data and the in-process runner cut them, so a served closed loop equals the
in-process one. A request is checked completely before the session changes: a bad request leaves the session as it
was.

Axis legend: H horizon, A model action width (32), S state dims, W 120 Hz samples, C force channels, arm axis
2 = [right, left].
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from amc_jax.conventions import CONTROL_HZ
from amc_jax.conventions import SAMPLES_PER_FRAME
from amc_jax.conventions import WRENCH_DIM
from amc_jax.conventions import WRENCH_HZ
from amc_jax.data.norm import NormStats
from amc_jax.data.norm import normalize
from amc_jax.runtime import session as runtime
from amc_jax.runtime.history import WrenchHistory
from amc_jax.runtime.session import Backend
from amc_jax.runtime.session import SessionSpec

__all__ = ["Backend", "HostSpec", "RequestError", "Session", "CONTROL_HZ", "WRENCH_HZ"]

PROMPT_KEY = "prompt"
MAX_WRENCH_SAMPLES = 4096  # per message: ~34 s of 120 Hz samples, far above any horizon


class RequestError(ValueError):
    """A request the server refuses; its message goes back to the client, the session is unchanged."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class HostSpec(SessionSpec):
    """What the host needs to know about the served checkpoint: the runtime's `SessionSpec` and the wire's names
    (the server's metadata is built from it)."""

    max_token_len: int
    cameras: tuple[tuple[str, str], ...]  # (request key = the dataset's camera name, model slot)
    optional_cameras: tuple[str, ...]
    route: str
    state_key: str = "observation.state"
    wrench_key: str = "observation.wrench"
    max_image_side: int = 4096

    def __post_init__(self):
        keys = [k for k, _ in self.cameras]
        bad = [c for c in self.optional_cameras if c not in keys]
        if bad:
            raise ValueError(f"optional_cameras {bad} are not cameras of this checkpoint ({keys})")
        if self.use_force and self.channels not in (WRENCH_DIM, WRENCH_DIM + self.state_dim):
            raise ValueError(
                f"the force route takes C={self.channels} channels per sample, but this robot's samples have "
                f"{WRENCH_DIM} (wrench) + {self.state_dim} (state) = {WRENCH_DIM + self.state_dim}: serve with "
                "--set use_force=false"
            )

    def metadata(self) -> dict:
        """Sent to every client on connect."""
        return {
            "server": "amc_jax",
            "protocol": 1,
            "route": self.route,
            "action_horizon": self.horizon,
            "action_dim": self.state_dim,
            "model_action_dim": self.model_action_dim,
            "state_dim": self.state_dim,
            "action_mode_out": "absolute joint targets in the state layout (robot units)",
            "control_hz": CONTROL_HZ,
            "wrench_hz": WRENCH_HZ,
            "samples_per_frame": SAMPLES_PER_FRAME,
            "rtc_update_offsets": list(self.rtc_offsets[1:]),  # what an RTC update may send; 0 is the chunk
            "rtc_offsets": list(self.rtc_offsets),
            "cameras": [k for k, _ in self.cameras],
            "camera_slots": dict(self.cameras),
            "optional_cameras": list(self.optional_cameras),
            "image_size": self.image_size,
            "max_prompt_tokens": self.max_token_len,
            "state_key": self.state_key,
            "wrench_key": self.wrench_key,
            "use_force": self.use_force,
        }


@dataclasses.dataclass
class _Request:
    kind: str  # "chunk" | "update" | "wrench"
    reset: bool = False
    prompt: str | None = None
    state: np.ndarray | None = None
    images: dict | None = None  # {model slot: uint8 (h, w, 3)}
    wrench: np.ndarray | None = None  # (k, 2, 6)
    wrench_state: np.ndarray | None = None  # (k, S)
    noise: np.ndarray | None = None  # (1, H, A)
    offset: int = 0


def _float_array(name: str, x, shape_desc: str) -> np.ndarray:
    if isinstance(x, (list, tuple)):
        try:
            x = np.asarray(x, np.float64)
        except (TypeError, ValueError):
            raise RequestError(f"{name!r} must be a float array {shape_desc}, got a list that is not numbers") from None
    if not isinstance(x, np.ndarray) or x.dtype.kind != "f":
        what = f"dtype {x.dtype}" if isinstance(x, np.ndarray) else type(x).__name__
        raise RequestError(f"{name!r} must be a float array {shape_desc}, got {what}")
    bad = ~np.isfinite(x)
    if bad.any():
        raise RequestError(f"{name!r} has non-finite values (NaN or inf) at {np.argwhere(bad)[:4].tolist()}")
    return np.asarray(x, np.float32)


class Session(runtime.Session):
    """One client's wrench history and the runtime's RTC cycle over a shared backend (see the module docstring)."""

    def __init__(self, spec: HostSpec, backend: Backend, stats: NormStats, tokenizer, *, seed: int = 0,
                 session_id: int = 0):  # fmt: skip
        super().__init__(spec, backend, stats, tokenizer, where="the served checkpoint")
        self.rng = np.random.default_rng([seed, session_id & 0xFFFFFFFF])
        self.history = WrenchHistory()
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []  # (sample (2, 6), state (S,)) of an open frame
        self._last_state: np.ndarray | None = None
        self._frames = 0  # frames since the session's (episode's) start; history may hold only the newest
        self.horizons = 0
        self._stale_after = max(spec.rtc_offsets) + 2 * spec.horizon + spec.slow_frames

    # ------------------------------------------------------------------ parsing (no side effects)
    def parse(self, msg) -> _Request:
        sp = self.spec
        if not isinstance(msg, dict):
            raise RequestError(f"a request must be a msgpack map, got {type(msg).__name__}")
        if any(not isinstance(k, str) for k in msg):
            raise RequestError(f"request keys must be strings, got {[k for k in msg if not isinstance(k, str)][:3]}")
        cam_keys = [k for k, _ in sp.cameras]
        common = {sp.state_key, sp.wrench_key, "wrench_state", "reset", "ack"}
        off = msg.get("rtc_offset", 0)
        if isinstance(off, (bool, float)) or not isinstance(off, (int, np.integer)):
            raise RequestError(f"'rtc_offset' must be an int, got {off!r}")
        off = int(off)
        if off != 0:
            kind, allowed = "update", common | {"rtc_offset"}
        elif PROMPT_KEY in msg or any(k in msg for k in cam_keys):
            kind, allowed = "chunk", common | {PROMPT_KEY, "rtc_offset", "noise", *cam_keys}
        elif "rtc_offset" in msg:  # {"rtc_offset": 0} alone: offset 0 is the horizon's own chunk, not an update
            raise RequestError(
                f"rtc_offset 0 is the chunk request itself (the horizon's first sampling, metadata 'rtc_offsets'): "
                f"send '{PROMPT_KEY}', '{sp.state_key}' and the cameras {cam_keys} for a new horizon; an RTC update "
                f"takes rtc_offset in {list(sp.rtc_offsets[1:])} (metadata 'rtc_update_offsets')"
            )
        elif sp.wrench_key in msg:
            kind, allowed = "wrench", common
        else:
            raise RequestError(
                f"empty request: send a chunk request ('{PROMPT_KEY}', '{sp.state_key}', cameras {cam_keys}), an "
                f"RTC update ('rtc_offset' in {list(sp.rtc_offsets[1:])}) or wrench samples ('{sp.wrench_key}')"
            )
        extra = sorted(set(msg) - allowed)
        if extra:
            if kind == "update":
                raise RequestError(
                    f"fields {extra} are not allowed in an RTC update (rtc_offset={off}): the prompt, images and "
                    f"noise are fixed for the horizon; allowed: {sorted(allowed)}"
                )
            unknown_cams = [k for k in extra if k.startswith("observation.images.") or "image" in k]
            hint = f" (this checkpoint's cameras: {cam_keys})" if unknown_cams else ""
            raise RequestError(f"unknown fields {extra}{hint}; allowed: {sorted(allowed)}")
        req = _Request(kind=kind, offset=off)
        req.reset = bool(msg.get("reset", False))
        if kind == "update" and self._cycle is None and not req.reset:
            raise RequestError(
                f"RTC update (rtc_offset={off}) before any chunk request in this session: request a chunk first "
                f"('{PROMPT_KEY}', '{sp.state_key}', cameras {cam_keys}), then update it at rtc_offset "
                f"{list(sp.rtc_offsets[1:])}"
            )
        if sp.state_key in msg:
            s = _float_array(sp.state_key, msg[sp.state_key], f"({sp.state_dim},)")
            if s.shape != (sp.state_dim,):
                raise RequestError(
                    f"'{sp.state_key}' must have shape ({sp.state_dim},) (the checkpoint's state width), got {s.shape}"
                )
            req.state = s
        if sp.wrench_key in msg:
            w = _float_array(sp.wrench_key, msg[sp.wrench_key], "(k, 2, 6)")
            if w.ndim != 3 or w.shape[1:] != (2, 6) or not 1 <= w.shape[0] <= MAX_WRENCH_SAMPLES:
                raise RequestError(
                    f"'{sp.wrench_key}' must be (k, 2, 6) with 1 <= k <= {MAX_WRENCH_SAMPLES} 120 Hz samples, oldest "
                    f"first, arms [right, left], [fx fy fz tx ty tz]; got {w.shape}"
                )
            req.wrench = w
        if "wrench_state" in msg:
            if req.wrench is None:
                raise RequestError(f"'wrench_state' needs '{sp.wrench_key}' (one state per sample)")
            ws = _float_array("wrench_state", msg["wrench_state"], f"(k, {sp.state_dim})")
            if ws.shape != (len(req.wrench), sp.state_dim):
                raise RequestError(f"'wrench_state' must be ({len(req.wrench)}, {sp.state_dim}), got {ws.shape}")
            req.wrench_state = ws
        last = None if req.reset else self._last_state
        if req.wrench is not None and req.wrench_state is None and req.state is None and last is None:
            # the force-state channels carry each frame's robot state
            raise RequestError(f"wrench samples need the robot state: send '{sp.state_key}' with (or before) them")
        if kind == "chunk":
            self._parse_chunk(msg, req)
        elif kind == "update":
            self._parse_update(req)
        self._check_frames(req)
        return req

    def _parse_chunk(self, msg, req: _Request) -> None:
        sp = self.spec
        prompt = msg.get(PROMPT_KEY)
        if not isinstance(prompt, str):
            raise RequestError(f"a chunk request needs '{PROMPT_KEY}' (str), got {type(prompt).__name__}")
        if req.state is None:
            raise RequestError(f"a chunk request needs '{sp.state_key}' ({sp.state_dim} floats)")
        images = {}
        for key, slot in sp.cameras:
            if key not in msg:
                if key in sp.optional_cameras:
                    continue  # a zero image with mask False, as the training pipeline masks a missing camera
                raise RequestError(
                    f"missing camera {key!r}; the checkpoint's cameras are {[k for k, _ in sp.cameras]} "
                    f"(optional: {list(sp.optional_cameras)})"
                )
            img = msg[key]
            if not isinstance(img, np.ndarray) or img.dtype != np.uint8:
                what = f"dtype {img.dtype}" if isinstance(img, np.ndarray) else type(img).__name__
                raise RequestError(f"camera {key!r} must be a uint8 array (h, w, 3), got {what}")
            if img.ndim != 3 or img.shape[2] != 3:
                hint = " (channels first? send (h, w, 3))" if img.ndim == 3 and img.shape[0] == 3 else ""
                raise RequestError(f"camera {key!r} must be (h, w, 3) RGB, got shape {img.shape}{hint}")
            if not (1 <= img.shape[0] <= sp.max_image_side and 1 <= img.shape[1] <= sp.max_image_side):
                raise RequestError(f"camera {key!r} size {img.shape[:2]} is outside 1..{sp.max_image_side} pixels")
            images[slot] = img
        norm_state = np.asarray(normalize(np.pad(req.state, (0, sp.model_action_dim - sp.state_dim)),
                                          self.stats["state"]))[: sp.state_dim]  # fmt: skip
        n = len(self.tokenizer.encode_prompt(prompt, norm_state if sp.discrete_state else None))
        if n > sp.max_token_len:
            raise RequestError(
                f"prompt too long: {n} tokens with the discretized state, the checkpoint's budget is "
                f"{sp.max_token_len} (shorten the prompt)"
            )
        if "noise" in msg:
            nz = _float_array("noise", msg["noise"], f"({self.spec.horizon}, {sp.model_action_dim})")
            if nz.shape != (sp.horizon, sp.model_action_dim):
                raise RequestError(f"'noise' must be ({sp.horizon}, {sp.model_action_dim}), got {nz.shape}")
            req.noise = nz[None]
        req.prompt, req.images = prompt, images

    def _parse_update(self, req: _Request) -> None:
        if req.reset:
            raise RequestError("'reset' starts a new episode: send it with a chunk request, not an RTC update")
        try:  # the runtime's rule (offsets after 0, increasing within the horizon), told as a bad request
            self.check_update(req.offset)
        except (ValueError, RuntimeError) as e:
            raise RequestError(str(e)) from None

    def _check_frames(self, req: _Request) -> None:
        """Whole frames at chunk / update requests; an update needs the frames of the executed steps."""
        if req.kind == "wrench":
            return
        pending = 0 if req.reset else len(self._pending)
        k = 0 if req.wrench is None else len(req.wrench)
        if (pending + k) % SAMPLES_PER_FRAME:
            raise RequestError(
                f"wrench samples must fill whole 30 Hz frames of {SAMPLES_PER_FRAME} at a {req.kind} request: "
                f"{pending} pending + {k} sent"
            )
        if req.kind == "update" and self.spec.use_force:
            c = self._cycle
            frames = self._frames + (pending + k) // SAMPLES_PER_FRAME
            if c["anchor"] is None:
                raise RequestError(
                    f"rtc_offset {req.offset} needs the wrench of the executed steps (the force route is on), but this "
                    f"horizon started without wrench samples; send '{self.spec.wrench_key}' or serve with "
                    "--set use_force=false"
                )
            have = frames - 1 - c["anchor"]
            if have < req.offset:
                raise RequestError(
                    f"rtc_offset {req.offset} needs {req.offset} frames after the horizon's anchor frame; the session "
                    f"has {have} (send the 4 wrench samples of every executed step)"
                )

    # ------------------------------------------------------------------ state changes
    def handle(self, msg) -> dict:
        """One request -> reply dict (RequestError for a bad one, the session then unchanged)."""
        t0 = time.perf_counter()
        req = self.parse(msg)
        if req.reset:
            self.reset()
        self._add_wrench(req)
        if req.kind == "wrench":
            return {"wrench_frames": self._frames, "pending_samples": len(self._pending)}
        out = self._start(req) if req.kind == "chunk" else self._update(req.offset)
        out["server_timing"]["infer_ms"] = 1e3 * (time.perf_counter() - t0)  # parse to reply, as openpi's infer_ms
        return out

    def reset(self) -> None:
        self.history = WrenchHistory()
        self._pending, self._last_state, self._frames, self._cycle = [], None, 0, None

    def _add_wrench(self, req: _Request) -> None:
        if req.state is not None:
            self._last_state = req.state
        if req.wrench is None:
            return
        for i, sample in enumerate(req.wrench):
            st = req.wrench_state[i] if req.wrench_state is not None else self._last_state
            self._pending.append((sample, st))
            if len(self._pending) == SAMPLES_PER_FRAME:
                self.history.append({"wrench": np.stack([s for s, _ in self._pending]), "state": st})
                self._pending = []
                self._frames += 1
        if req.wrench_state is not None:
            self._last_state = req.wrench_state[-1] if req.state is None else req.state
        c = self._cycle
        if c is not None and c["anchor"] is not None and self._frames - 1 - c["anchor"] > self._stale_after:
            # the client left this horizon long ago: drop it (a later update is refused) and bound the history
            self._cycle = c = None
        if c is None or c["anchor"] is None:  # no window of the current horizon reaches back into the history
            self._trim()

    def _history_index(self, anchor: int) -> int:
        """Index in `history` of session frame `anchor` (the history keeps only the newest frames)."""
        return anchor - (self._frames - len(self.history))

    def _trim(self) -> None:
        """Keep the frames a window can still reach: the slow window's frames up to the newest one."""
        self.history.keep_newest(self.spec.slow_frames)

    def _start(self, req: _Request) -> dict:
        sp = self.spec
        self._trim()
        anchor = self._frames - 1 if self._frames else None  # None: no wrench yet, the zero history
        noise = req.noise if req.noise is not None else self.rng.standard_normal((1, sp.horizon, sp.model_action_dim))
        actions, timing = self.chunk({"state": req.state, "images": req.images}, req.prompt, noise, self.history,
                                     anchor)  # fmt: skip
        self.horizons += 1
        return self._reply(actions, timing)

    def _update(self, offset: int) -> dict:
        return self._reply(*self.rtc_update(offset, self.history))

    def _reply(self, actions: np.ndarray, timing: dict) -> dict:
        c = self._cycle
        return {
            "actions": actions,
            "rtc_offset": c["offset"],
            "horizon_index": self.horizons,
            "anchor_frame": -1 if c["anchor"] is None else c["anchor"],
            "wrench_frames": self._frames,
            "server_timing": timing,
        }
