"""The inference runtime below evaluation and serving: one RTC cycle, written once, over a model backend.

  inputs.py       numpy input assembly: `observation_batch` (the training-batch layout of raw observations),
                  `force_arrays` (normalized force windows), `zero_force` (the zero history)
  history.py      `WrenchHistory`: per-frame wrench and state since the episode start, cut into the model's force
                  windows exactly as the training data cuts them (numpy; imports no JAX, the serving client uses it)
  session.py      `Session`: one 50-step horizon at a time over a `Backend` (a chunk at offset 0, the RTC suffix
                  regenerations at the later offsets), `SessionSpec` what it needs to know of the model
  backend_jax.py  `JaxBackend`: the route's jitted encode / condition kernels / sampler on a flax model
                  (`InferenceConfig`: the data conventions the checkpoint was trained with)

Who drives it: `amc_jax.eval.policy.RTCRunner` is a `Session` over the policy's `JaxBackend` (the in-process closed
loop); `amc_jax.serve.host.Session` is a `Session` that parses wire requests and frames 120 Hz samples, over the
JAX backend or the torch port (`amc_jax.serve.backend_torch`). Both therefore run the same cycle.

This package's `__init__` imports nothing, so the numpy modules (`history`) load without JAX.
"""
