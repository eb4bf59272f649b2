"""Serving a trained checkpoint on a robot: an openpi-compatible websocket policy server with real-time chunking
and the force fast loop (`python -m amc_jax.serve --checkpoint DIR [--port 8000] [--backend jax|torch]`).

Wire: openpi's (msgpack, numpy arrays as tagged maps, `amc_jax.serve.wire`); on connect the server sends its
metadata; each request gets one reply, or a text frame "amc_jax.serve: bad request: ..." (the connection and the
session stay as they were). `openpi_client.websocket_client_policy.WebsocketClientPolicy(host, port).infer(obs)`
works unmodified; `amc_jax.serve.client.PolicyClient` is ours.

Request fields (keys are the checkpoint's dataset feature names; the metadata lists them):
  chunk request (a new 50-step horizon; the VLM prefix is computed once for it)
    "prompt"                     str, within the checkpoint's token budget with the discretized state
    "observation.state"          float (S,)   S = the trained state width (metadata "state_dim")
    camera keys                  uint8 (h, w, 3) RGB per camera of metadata "cameras" (the training camera_map's
                                 dataset names, e.g. "observation.images.base"); any size (resized with pad); a
                                 camera in "optional_cameras" may be omitted (zero image, mask False, as in training)
    "observation.wrench"         optional float (k, 2, 6): the 120 Hz samples since the last message, oldest first,
                                 arms [right, left], [fx fy fz tx ty tz] in the sensor frame
    "wrench_state"               optional float (k, S): the robot state at each sample (default: the message's state)
    "noise"                      optional float (H, 32): the flow's initial noise (reproducible runs)
    "reset"                      optional bool: a new episode (clears the session's wrench history first)
  RTC update (regenerates the suffix h >= i of the current horizon with the newest wrench)
    "rtc_offset"                 int i in metadata "rtc_offsets" (> 0), increasing within a horizon
    "observation.wrench", "wrench_state", "observation.state"   the samples of the executed steps, as above
  wrench samples (between observations, e.g. one 120 Hz sample per message)
    "observation.wrench" [+ "wrench_state", "observation.state"], "ack": false for no reply
Mode 1, wrench with each observation: a chunk / update request carries the samples recorded since the previous one.
Mode 2, wrench in between: wrench messages stream the samples as they arrive, the requests carry none. Either way
the samples must fill whole 30 Hz frames (4 samples) at each chunk / update request, and an update at offset i needs
the i frames of the steps executed since the horizon's anchor (the force route reads them); a session with no wrench
at all gets zero force input at chunk requests.

Reply: "actions" float32 (H, S) absolute joint targets in the state layout (robot units), "rtc_offset",
"horizon_index", "anchor_frame", "wrench_frames", "server_timing" {"infer_ms", "encode_ms", "force_ms",
"denoise_ms", "assemble_ms", "prev_total_ms"} (an update reports no encode: the prefix is the horizon's).

Layout: `host` (backend-neutral: request checks, 120 Hz wrench framing, replies; a `Session` of the runtime, whose
`amc_jax.runtime.session` holds the RTC cycle, input assembly and un-normalization), `backend_torch` (the amc_torch
port behind `runtime.session.Backend`; the JAX backend is the policy's own, `amc_jax.runtime.backend_jax`), `server`
(websockets, sessions), `wire` (codec), `client` (PolicyClient, RemoteRunner; imports no JAX), `sim_robot` (the
simulator's closed loop through the socket).
"""
