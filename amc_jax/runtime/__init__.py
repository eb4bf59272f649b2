"""The inference runtime below evaluation and serving: what the in-process policy and the policy server share.

  inputs.py       numpy input assembly: `observation_batch` (the training-batch layout of raw observations),
                  `force_arrays` (normalized force windows), `zero_force` (the zero history)
  history.py      `WrenchHistory`: per-frame wrench and state since the episode start, cut into the model's force
                  windows exactly as the training data cuts them (numpy; imports no JAX, the serving client uses it)

This package's `__init__` imports nothing, so the numpy modules (`history`) load without JAX.
"""
