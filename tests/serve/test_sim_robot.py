"""sim_robot's progress bar and latency summary, on a fake connection (no server, no model)."""

from __future__ import annotations

import numpy as np

from amc_jax.serve import client as client_lib
from amc_jax.serve import sim_robot


class FakeClient:
    metadata = {"rtc_offsets": [0, 10], "action_horizon": 4, "model_action_dim": 8, "state_key": "observation.state",
                "wrench_key": "observation.wrench", "camera_slots": {}}  # fmt: skip

    def __init__(self, uri, **kw):
        self.sent = []

    def infer(self, msg, timeout=None):
        self.sent.append(msg)
        ms = 20.0 if msg.get("rtc_offset") else 50.0
        return {"actions": np.zeros((4, 2), np.float32), "server_timing": {"infer_ms": ms}}

    def close(self):
        pass


def test_timed_runner_counts_episodes_and_summarizes_latency(monkeypatch, capsys):
    monkeypatch.setattr(client_lib, "PolicyClient", FakeClient)
    r = sim_robot.TimedRunner("ws://fake", episodes=2, progress=True)
    for _ in range(2):
        r.new_history()
        r.start({"state": np.zeros(2, np.float32)}, "p", noise=np.zeros((4, 8), np.float32))
        r.update(10)
    assert r._bar.n == 1  # the first episode is done when the second starts
    r.close()
    assert r._bar.n == 2 and "sim_robot" in capsys.readouterr().err  # the bar, on stderr
    s = sim_robot.latency_summary(r.round_trip_ms, r.server_ms)
    assert s["chunk"]["round_trip"]["n"] == 2 and s["update"]["round_trip"]["n"] == 2
    assert s["chunk"]["server_infer"]["median_ms"] == 50.0 and s["update"]["server_infer"]["max_ms"] == 20.0
    table = sim_robot.latency_table(s)
    assert "| chunk | 2 |" in table and "| RTC update | 2 |" in table and "50.0 / 50.0 / 50.0" in table
    empty = sim_robot.latency_table(sim_robot.latency_summary({}, {}))
    assert "| chunk | 0 | - | - |" in empty
