"""SIGTERM to the policy server (what Docker, Kubernetes and systemd send): the request in flight is answered, a
request sent meanwhile is refused with a text reply, every connection closes with 1001 and `serve_forever` returns
(so `python -m amc_jax.serve` exits 0). In process, on a slow stub backend (no model compute)."""

from __future__ import annotations

import asyncio
import os
import signal
import time

import numpy as np
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from amc_jax.serve import wire
from amc_jax.serve.host import Session
from amc_jax.serve.server import PolicyServer
from amc_jax.serve.server import ServeConfig
from amc_jax.serve.server import build
from tests.serve.conftest import sim_like_obs
from tests.serve.test_host import Stub


class SlowStub(Stub):
    def denoise(self, *a):
        time.sleep(0.6)  # the request is in flight when SIGTERM arrives
        return super().denoise(*a)


@pytest.fixture(scope="module")
def amc(amc_checkpoint):
    spec, _, stats, tok = build(str(amc_checkpoint), ServeConfig(xla_opt_level=0))
    return spec, stats, tok


def test_sigterm_finishes_in_flight_requests_and_closes_with_1001(amc):
    spec, stats, tok = amc
    stub = SlowStub(spec.horizon, spec.model_action_dim)
    srv = PolicyServer(spec, stub, stats, tok, ServeConfig(warmup=False))
    obs = sim_like_obs(np.random.default_rng(0))
    assert isinstance(Session(spec, stub, stats, tok).handle(dict(obs))["actions"], np.ndarray)  # the stub serves

    async def scenario():
        ready = asyncio.get_running_loop().create_future()
        task = asyncio.create_task(srv.serve_forever("127.0.0.1", 0, ready=ready.set_result))
        host, port = await asyncio.wait_for(ready, 30)
        async with connect(f"ws://{host}:{port}", compression=None) as ws, \
                connect(f"ws://{host}:{port}", compression=None) as idle:  # fmt: skip
            await ws.recv()  # metadata
            await idle.recv()
            await ws.send(wire.encode(obs))
            await asyncio.sleep(0.2)  # the chunk is being computed
            os.kill(os.getpid(), signal.SIGTERM)
            await asyncio.sleep(0.05)
            await idle.send(wire.encode(obs))  # arrives while draining: refused, not lost silently
            refused = await idle.recv()
            reply = wire.decode(await ws.recv())  # the request in flight is answered
            codes = []
            for c in (ws, idle):
                with pytest.raises(ConnectionClosed) as e:
                    await c.recv()
                codes.append(e.value.rcvd.code)
        await asyncio.wait_for(task, 30)  # serve_forever returns: the process exits 0
        return reply, refused, codes

    before = signal.getsignal(signal.SIGTERM)
    reply, refused, codes = asyncio.run(scenario())
    assert reply["actions"].shape == (spec.horizon, spec.state_dim)
    assert isinstance(refused, str) and "shutting down" in refused
    assert codes == [1001, 1001]
    assert signal.getsignal(signal.SIGTERM) == before  # the process's own handler is back
