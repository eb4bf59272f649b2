"""A real server process on loopback (one per module: the tiny checkpoint, JAX backend, float32 compute): openpi's
own client unmodified, bad requests answered with a clear error while the server keeps serving, two sessions at once,
RTC over the wire, and the simulator's closed loop through the socket equal to the in-process closed loop."""

from __future__ import annotations

import json
import socket
import time

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from amc_jax.serve import wire
from amc_jax.serve.client import PolicyClient
from amc_jax.serve.client import ServerError
from tests.serve.conftest import running_server
from tests.serve.conftest import sim_like_obs

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def server(amc_checkpoint):
    with running_server(amc_checkpoint, "dtype=float32", "max_message_mb=1") as s:
        yield s


def frames(rng, n):
    return rng.normal(0, 8, (4 * n, 2, 6)).astype(np.float32)


def test_openpi_client_unmodified(server):
    wcp = pytest.importorskip("openpi_client.websocket_client_policy")
    c = wcp.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    md = c.get_server_metadata()
    assert md["server"] == "amc_jax" and md["action_horizon"] == 50 and md["action_dim"] == 16
    assert md["rtc_offsets"] == [0, 10, 20, 30, 40] and md["use_force"] and md["backend"] == "jax"
    obs = sim_like_obs(np.random.default_rng(0))
    out = c.infer(obs)
    a = out["actions"]
    assert a.shape == (50, 16) and a.dtype == np.float32 and np.isfinite(a).all()
    assert {"infer_ms", "encode_ms", "denoise_ms", "prev_total_ms"} <= set(out["server_timing"])
    # an error comes back as openpi's text frame (its client raises it); the next request is served
    with pytest.raises(RuntimeError, match="missing camera 'observation.images.base'"):
        c.infer({k: v for k, v in obs.items() if k != "observation.images.base"})
    again = c.infer({**obs, "noise": np.zeros((50, 32), np.float32)})
    assert again["server_timing"]["prev_total_ms"] > 0 and again["actions"].shape == (50, 16)


BAD = {
    "missing camera": (lambda o: o.pop("observation.images.right_wrist"), "missing camera"),
    "extra camera": (lambda o: o.update({"observation.images.top": o["observation.images.base"]}), "unknown fields"),
    "state width": (lambda o: o.update({"observation.state": np.zeros(14, np.float32)}), r"shape \(16,\)"),
    "image dtype": (lambda o: o.update({"observation.images.base": np.zeros((8, 8, 3), np.float64)}), "uint8"),
    "image size": (lambda o: o.update({"observation.images.base": np.zeros((8, 8), np.uint8)}), r"\(h, w, 3\)"),
    "nan state": (lambda o: o["observation.state"].__setitem__(0, np.nan), "non-finite"),
    "nan wrench": (lambda o: o.update({"observation.wrench": np.full((4, 2, 6), np.nan, np.float32)}), "non-finite"),
    "long prompt": (lambda o: o.update({"prompt": "open the drawer " * 40}), "prompt too long"),
}


def test_bad_requests_get_an_error_and_the_server_keeps_serving(server):
    rng = np.random.default_rng(1)
    with PolicyClient(server.uri) as c:
        good = sim_like_obs(rng)
        ref = c.infer({**good, "noise": np.zeros((50, 32), np.float32)})["actions"]
        for name, (change, match) in BAD.items():
            o = sim_like_obs(rng)
            change(o)
            with pytest.raises(ServerError, match="bad request: .*" + match):
                c.infer(o)
            assert name
        # malformed msgpack and a bad array map, sent raw
        for raw, match in ((b"\xc1\xff\x00", "malformed msgpack"),
                           (wire.encode({"x": 1})[:-1] + b"\xc4", "malformed msgpack")):  # fmt: skip
            c.ws.send(raw)
            reply = c.ws.recv(60)
            assert isinstance(reply, str) and match in reply, reply
        bad_arr = {"prompt": "p", "observation.state": {b"__ndarray__": True, b"data": b"\x00" * 3, b"dtype": "<f4",
                                                        b"shape": [16]}}  # fmt: skip
        import msgpack

        c.ws.send(msgpack.packb(bad_arr))
        assert "needs 64 bytes, got 3" in c.ws.recv(60)
        # an unacknowledged message that fails: no reply to it, its error comes with the next reply
        c.send({"observation.wrench": np.full((1, 2, 6), np.nan, np.float32), "observation.state": good[
            "observation.state"]})  # fmt: skip
        # the same session still serves, and bad requests changed nothing in it
        again = c.infer({**good, "noise": np.zeros((50, 32), np.float32)})
        assert len(again["deferred_errors"]) == 1 and "non-finite" in again["deferred_errors"][0]
        np.testing.assert_array_equal(again["actions"], ref)


def test_oversized_message_closes_only_that_connection(server):
    with PolicyClient(server.uri) as c:
        big = np.zeros((700, 800, 3), np.uint8)  # 1.6 MB > max_message_mb=1
        with pytest.raises(ConnectionClosed) as e:
            c.infer({**sim_like_obs(np.random.default_rng(2)), "observation.images.base": big})
        assert e.value.rcvd is not None and e.value.rcvd.code == 1009  # message too big, the limit in the reason
        assert "1048576" in e.value.rcvd.reason
    with PolicyClient(server.uri) as c:
        assert c.infer(sim_like_obs(np.random.default_rng(3)))["actions"].shape == (50, 16)


def test_client_disconnecting_mid_chunk(server):
    rng = np.random.default_rng(4)
    for _ in range(3):  # close while the server computes the chunk
        ws = connect(server.uri, compression=None)
        ws.recv(30)
        ws.send(wire.encode(sim_like_obs(rng)))
        ws.close()
    # raw TCP drop without a close handshake
    s = socket.create_connection(("127.0.0.1", server.port))
    s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n")
    s.close()
    time.sleep(0.5)
    assert server.alive()
    with PolicyClient(server.uri) as c:
        assert c.infer(sim_like_obs(rng))["actions"].shape == (50, 16)


def _horizon(c: PolicyClient, obs, noise, w) -> list[np.ndarray]:
    out = [c.infer({**obs, "noise": noise, "reset": True, "observation.wrench": w[:4]})["actions"]]
    for j, off in enumerate((10, 20)):
        seg = w[4 + 40 * j : 4 + 40 * (j + 1)]
        out.append(c.infer({"rtc_offset": off, "observation.wrench": seg})["actions"])
    return out


def test_two_clients_do_not_share_rtc_state(server):
    """Interleaved RTC horizons of two sessions equal the same horizons run alone; updates keep the executed prefix
    and respond to the wrench."""
    rng = np.random.default_rng(5)
    obs = [sim_like_obs(rng), {**sim_like_obs(rng), "prompt": "move the left arm forward"}]
    noise = [rng.standard_normal((50, 32)).astype(np.float32) for _ in range(2)]
    w = [frames(rng, 81), frames(rng, 81)]
    with PolicyClient(server.uri) as a:
        alone = [_horizon(a, obs[i], noise[i], w[i]) for i in range(2)]
    with PolicyClient(server.uri) as a, PolicyClient(server.uri) as b:
        cl = (a, b)
        both = [[cl[i].infer({**obs[i], "noise": noise[i], "reset": True, "observation.wrench": w[i][:4]})["actions"]]
                for i in range(2)]  # fmt: skip
        for j, off in enumerate((10, 20)):
            for i in (1, 0):
                seg = w[i][4 + 40 * j : 4 + 40 * (j + 1)]
                both[i].append(cl[i].infer({"rtc_offset": off, "observation.wrench": seg})["actions"])
    for i in range(2):
        for x, y in zip(alone[i], both[i]):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(alone[i][1][:10], alone[i][0][:10])  # the executed prefix is committed
        np.testing.assert_array_equal(alone[i][2][:20], alone[i][1][:20])
        assert np.abs(alone[i][1][10:] - alone[i][0][10:]).max() > 1e-6  # the suffix moved with the new wrench
    assert np.abs(alone[0][0] - alone[1][0]).max() > 1e-4


def test_closed_loop_through_the_socket_equals_in_process(server, amc_checkpoint, tmp_path, monkeypatch):
    """`python -m amc_jax.serve.sim_robot --server ws://...` (both wrench modes) executes exactly the actions, and
    so scores exactly, what `python -m amc_jax.eval --protocol closed_loop --checkpoint` executes for the seed."""
    from amc_jax.eval import cli
    from amc_jax.eval.records import read_records
    from amc_jax.serve import sim_robot
    from amc_jax.sim.env import SimEnv

    executed: list[np.ndarray] = []
    step = SimEnv.step_action

    def recording(self, action, **kw):
        executed.append(np.array(action, np.float64))
        return step(self, action, **kw)

    monkeypatch.setattr(SimEnv, "step_action", recording)
    sets = ["closed_loop.tasks=[plug]", "closed_loop.trials=1", "closed_loop.max_steps=60",
            "closed_loop.image_size=[32,32]", "closed_loop_oracle=expert"]  # fmt: skip
    runs = {}
    for name, main, extra in (
        ("in_process", cli.main, ["--protocol", "closed_loop", "--checkpoint", str(amc_checkpoint), "--set",
                                  "num_steps=2", "--set", "xla_opt_level=0", "--set", "dtype=float32"]),
        ("served", sim_robot.main, ["--server", server.uri]),
        ("served_streaming", sim_robot.main, ["--server", server.uri, "--stream-wrench"]),
    ):  # fmt: skip
        executed.clear()
        main(["--out", str(tmp_path / name), *extra, *[a for s in sets for a in ("--set", s)]])
        res = json.loads((tmp_path / name / "closed_loop.json").read_text())
        _, trials = read_records(tmp_path / name / "records.jsonl.gz", "closed_loop")  # the per-trial records
        runs[name] = (res["table"], trials, np.stack(executed))
    table, trials, acts = runs["in_process"]
    assert acts.shape[0] > 60 and acts.shape[1] == 16  # the expert oracle's own rollout, then the trial
    for name in ("served", "served_streaming"):
        assert runs[name][0] == table and runs[name][1] == trials, name
        np.testing.assert_array_equal(runs[name][2], acts)
        latency = json.loads((tmp_path / name / "eval_config.json").read_text())["latency"]
        assert latency["chunk"]["round_trip"]["n"] >= 1 and latency["update"]["round_trip"]["n"] >= 1
