"""The websocket policy server: a checkpoint loaded from its assets alone, one host `Session` per connection.

Protocol (openpi's, so `openpi_client.websocket_client_policy.WebsocketClientPolicy` works unmodified): on connect
the server sends the metadata (a msgpack map, `HostSpec.metadata` + backend and session id); then each binary
msgpack request gets one binary msgpack reply, `{"actions": (H, state_dim) float32, ..., "server_timing": {...}}`,
or, for a bad request, a text frame `amc_jax.serve: bad request: ...` (openpi's client raises it as RuntimeError);
the connection stays open and the session unchanged after a bad request. A message sent with `"ack": false` gets
no reply; if it fails, its error comes with the next reply (`deferred_errors`, or appended to the next error text).
A message over `max_message_mb` closes that connection with code 1009 (message too big; the limit is named in the
close reason) before it is read into memory. `GET /healthz` answers 200.

SIGTERM (what Docker, Kubernetes and systemd send) drains: the server stops accepting connections, finishes the
requests in flight (up to `drain_timeout_s`), refuses any request that arrives meanwhile with a text reply, closes
every connection with code 1001 (going away) and returns, so the process exits 0. SIGINT does the same through
KeyboardInterrupt's cancellation, without waiting for requests in flight.

Compute runs on one worker thread (requests of all clients queue there; the event loop keeps answering pings and
new connections); a client that disconnects while its chunk is computed is dropped after the computation.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import http
import itertools
import logging
import signal
import time
import traceback

from websockets.asyncio.server import serve
from websockets.exceptions import ConnectionClosed

from amc_jax import entry
from amc_jax.serve import wire
from amc_jax.serve.host import HostSpec
from amc_jax.serve.host import RequestError
from amc_jax.serve.host import Session

__all__ = ["BACKENDS", "PolicyServer", "ServeConfig", "build", "run"]

log = logging.getLogger("amc_jax.serve")
BACKENDS = ("jax", "torch")


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    """`--set` options of `python -m amc_jax.serve`."""

    backend: str = "jax"  # "jax" | "torch" (the exported amc_torch port)
    host: str = "0.0.0.0"
    port: int = 8000
    num_steps: int = 10  # Euler steps
    use_force: bool | None = None  # None: on when the checkpoint's route and training data have a force input
    optional_cameras: tuple[str, ...] = ()  # cameras a request may omit (zero image, mask False, as in training)
    dtype: str | None = None  # JAX compute dtype (None: the checkpoint's); "float32" matches the torch backend
    xla_opt_level: int | None = None  # e.g. 0: fast CPU compiles of tiny models
    guidance: float | None = None  # RSS gamma (route plain); None: the checkpoint config's
    seed: int = 0  # noise of requests that send none: per session, from (seed, session id)
    max_message_mb: float = 16.0
    max_image_side: int = 4096
    export_dir: str | None = None  # torch: where the export is written (None: a temporary directory)
    warmup: bool = True  # compile (one chunk + one RTC update) before accepting clients
    drain_timeout_s: float = 30.0  # SIGTERM: how long requests in flight may take to finish before the close

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.dtype not in (None, "float32", "bfloat16"):
            raise ValueError(f"dtype must be float32 or bfloat16 (or None), got {self.dtype!r}")
        if not self.max_message_mb > 0:
            raise ValueError(f"max_message_mb must be > 0, got {self.max_message_mb}")
        object.__setattr__(self, "optional_cameras", tuple(self.optional_cameras))


def build(checkpoint: str, scfg: ServeConfig):
    """(HostSpec, backend, norm stats, tokenizer) of a checkpoint directory, from its assets alone."""
    from amc_jax.data.source import CAMERA_SLOTS
    from amc_jax.eval.checkpoint import PolicyOptions
    from amc_jax.eval.checkpoint import load_policy
    from amc_jax.nn.routes import get_route

    opts = PolicyOptions(num_steps=scfg.num_steps, use_force=scfg.use_force, guidance=scfg.guidance,
                         dtype=scfg.dtype, xla_opt_level=scfg.xla_opt_level)  # fmt: skip
    policy, cfg = load_policy(checkpoint, opts)
    route, mc = get_route(cfg.route), policy.model.config
    # eval's protocols run a force-free route without force; a server asked for force on one is misconfigured
    if scfg.use_force and not route.uses_force:
        raise ValueError(f"use_force: this checkpoint is route {route.name!r}, which has no force input")
    cmap = dict(cfg.data.camera_map) if cfg.data.vision else {}
    cameras = tuple((cmap[s], s) for s in CAMERA_SLOTS if cmap.get(s) is not None)
    session = policy.backend.session_spec()  # the runtime's view of the model and its data conventions
    spec = HostSpec(
        **{f.name: getattr(session, f.name) for f in dataclasses.fields(session)},
        max_token_len=mc.max_token_len, cameras=cameras, optional_cameras=scfg.optional_cameras, route=route.name,
        state_key=cfg.data.state_key, wrench_key=cfg.data.wrench_key or "observation.wrench",
        max_image_side=scfg.max_image_side,
    )  # fmt: skip
    if scfg.backend == "jax":
        backend = policy.backend  # the policy's own jitted route functions (amc_jax.runtime.backend_jax)
    else:
        from amc_jax.serve.backend_torch import TorchBackend

        backend = TorchBackend.from_policy(policy, scfg.export_dir)
    return spec, backend, policy.stats, policy.tokenizer


def warmup(spec: HostSpec, backend, stats, tokenizer) -> float:
    """One chunk and one RTC update on a scratch session (compiles every jitted function); seconds taken."""
    import numpy as np

    t = time.perf_counter()
    s = Session(spec, backend, stats, tokenizer, session_id=2**32 - 1)
    state = np.zeros(spec.state_dim, np.float32)
    msg = {"prompt": "warm up", spec.state_key: state,
           **{k: np.zeros((spec.image_size, spec.image_size, 3), np.uint8) for k, _ in spec.cameras}}  # fmt: skip
    if spec.use_force:
        msg[spec.wrench_key] = np.zeros((4, 2, 6), np.float32)
    s.handle(msg)
    if len(spec.rtc_offsets) > 1:
        off = spec.rtc_offsets[1]
        up = {"rtc_offset": off}
        if spec.use_force:
            up |= {spec.wrench_key: np.zeros((4 * off, 2, 6), np.float32), spec.state_key: state}
        s.handle(up)
    return time.perf_counter() - t


class PolicyServer:
    def __init__(self, spec: HostSpec, backend, stats, tokenizer, scfg: ServeConfig):
        self.spec, self.backend, self.stats, self.tokenizer, self.cfg = spec, backend, stats, tokenizer, scfg
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="amc-serve")
        self._ids = itertools.count()
        self.metadata = {**spec.metadata(), "backend": backend.name, "num_steps": scfg.num_steps}
        self.draining = False  # SIGTERM received: in-flight requests finish, new ones are refused
        self._busy = 0  # requests between receipt and reply
        self._stop: asyncio.Event | None = None

    def _health(self, connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    async def handler(self, ws) -> None:
        sid = next(self._ids)
        session = Session(self.spec, self.backend, self.stats, self.tokenizer, seed=self.cfg.seed, session_id=sid)
        loop = asyncio.get_running_loop()
        log.info("session %d: connected from %s", sid, ws.remote_address)
        prev_total = None
        deferred: list[str] = []  # errors of unacknowledged messages, reported with the next reply
        try:
            await ws.send(wire.encode({**self.metadata, "session": sid}))
            async for message in ws:
                t0 = time.perf_counter()
                msg = None
                if self.draining:  # SIGTERM: the requests in flight finish, no new one starts
                    await ws.send("amc_jax.serve: shutting down (SIGTERM): request refused; reconnect to a new server")
                    continue
                self._busy += 1
                try:
                    try:
                        msg = wire.decode(message)
                        reply = await loop.run_in_executor(self._executor, session.handle, msg)
                    except Exception as e:  # noqa: BLE001 - bad requests, and server bugs: report, keep serving
                        if isinstance(e, (wire.WireError, RequestError)):
                            log.info("session %d: bad request: %s", sid, e)
                            text = f"amc_jax.serve: bad request: {e}"
                        else:
                            log.error("session %d: internal error\n%s", sid, traceback.format_exc())
                            text = f"amc_jax.serve: internal error: {type(e).__name__}: {e}"
                        if isinstance(msg, dict) and msg.get("ack", True) is False:
                            deferred.append(text)  # no reply to this one: a text frame now would desync the client
                            continue
                        if deferred:
                            text += f" (and {len(deferred)} unacknowledged messages failed: {deferred})"
                            deferred = []
                        await ws.send(text)
                        continue
                    if "actions" not in reply and isinstance(msg, dict) and msg.get("ack", True) is False:
                        continue  # a wrench message sent without acknowledgement
                    if deferred:
                        reply["deferred_errors"], deferred = deferred, []
                    if "server_timing" in reply:
                        reply["server_timing"]["prev_total_ms"] = prev_total
                    await ws.send(wire.encode(reply))
                    prev_total = 1e3 * (time.perf_counter() - t0)
                finally:
                    self._busy -= 1
        except ConnectionClosed as e:
            log.info("session %d: connection closed (%s)", sid, e)
        finally:
            log.info("session %d: ended after %d horizons", sid, session.horizons)

    def request_stop(self) -> None:
        """What SIGTERM does: begin the drain (`serve_forever` then closes every connection with 1001 and returns)."""
        if self._stop is not None and not self._stop.is_set():
            log.info("SIGTERM: finishing %d request(s) in flight, then closing every connection (1001)", self._busy)
            self._stop.set()

    async def _drain(self) -> None:
        self.draining = True
        deadline = time.monotonic() + self.cfg.drain_timeout_s
        while self._busy and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        if self._busy:
            log.warning("SIGTERM: %d request(s) still running after %.0f s; closing anyway", self._busy,
                        self.cfg.drain_timeout_s)  # fmt: skip

    async def serve_forever(self, host: str, port: int, ready=None) -> None:
        """Serve until SIGTERM (or `request_stop`): then drain, close every connection with 1001 and return."""
        loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        previous, previous_int = signal.getsignal(signal.SIGTERM), None
        try:
            loop.add_signal_handler(signal.SIGTERM, self.request_stop)
            handled = True
            # the start-up handler (entry.exit_on_startup_signals: exit 75 at once) gives way: SIGTERM drains, Ctrl-C
            # is a KeyboardInterrupt again (python -m amc_jax.serve ends with rc 0)
            entry.startup_over()
            if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
                previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
        except (NotImplementedError, RuntimeError, ValueError):  # not the main thread / no signals on this loop
            handled = False
        try:
            async with serve(
                self.handler,
                host,
                port,
                compression=None,
                max_size=int(self.cfg.max_message_mb * 2**20),
                process_request=self._health,
            ) as server:
                bound = server.sockets[0].getsockname()[:2] if server.sockets else (host, port)
                if ready is not None:
                    ready(bound)
                await self._stop.wait()
                server.server.close()  # the listener: no new connections while the requests in flight finish
                await self._drain()
                server.close(close_connections=True)  # every connection: 1001 going away
                await server.wait_closed()
            log.info("stopped (SIGTERM): every connection closed")
        finally:
            if handled:
                loop.remove_signal_handler(signal.SIGTERM)
                signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
                if previous_int is not None:
                    signal.signal(signal.SIGINT, previous_int)


def run(checkpoint: str, scfg: ServeConfig) -> None:
    spec, backend, stats, tok = build(checkpoint, scfg)
    if scfg.warmup:
        secs = warmup(spec, backend, stats, tok)
        log.info("warm-up (compile) took %.1f s", secs)
    srv = PolicyServer(spec, backend, stats, tok, scfg)

    def ready(bound):
        # tests and scripts wait for this line
        print(f"amc_jax.serve: serving {checkpoint} ({scfg.backend}, route {spec.route}) on ws://{bound[0]}:{bound[1]}",
              flush=True)  # fmt: skip

    asyncio.run(srv.serve_forever(scfg.host, scfg.port, ready))
