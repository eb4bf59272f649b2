"""The torch backend of the policy server: the exported `amc_torch` port behind the host's `Backend` interface.

The checkpoint is exported with `amc_jax.export.export` (what `tools/export_torch.py` writes) into `export_dir` (a
temporary directory by default) and loaded with `amc_torch.load`; the graph computes in float32. Routes: AMC and the
plain pi0.5 backbone; ForceVLA and RSS's guided sampler have no torch port and are refused by name. What the wrench
does at each RTC step is the route's `condition` (`amc_jax.nn.routes`) over this backend's `force_correct`.

Inputs arrive in the training-batch layout (numpy) and are converted exactly as `Observation.from_batch` converts
them (uint8 images to float32 in [-1, 1] as x / 127.5 - 1), so a float32 JAX backend and this one agree within the
export parity test's tolerance.

Axis legend: B batch (1), H horizon, A model action width, Z latent width, arm axis 2 = [right, left].
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from amc_jax.nn.routes import get_route

__all__ = ["TorchBackend", "export_checkpoint"]


def export_checkpoint(params, model, out_dir: str | Path, norm_stats: dict | None = None) -> Path:
    """Write the amc_torch export of `params` (AMCPolicy or the plain backbone) into out_dir."""
    from amc_jax.export import export

    amc = getattr(model, "amc_config", None)
    force = getattr(model, "force_config", None)
    export(params, out_dir, model_config=model.config, amc_config=amc, force_config=force, norm_stats=norm_stats)
    return Path(out_dir)


def _check_route(route, guided: bool) -> None:
    """The torch port runs AMCPolicy and the plain backbone; a force-token route or guided sampling has no port."""
    rd = get_route(route)
    if rd.force_token or guided:
        what = "RSS guided sampling" if guided else f"route {rd.name!r}"
        raise ValueError(f"the torch backend serves the AMC and plain routes (unguided); {what} has no torch port: "
                         "serve it with --backend jax")  # fmt: skip


class TorchBackend:
    name = "torch"

    def __init__(self, export_dir: str | Path, *, route: str, num_steps: int, guided: bool = False, _tmp=None):
        import amc_torch

        _check_route(route, guided)
        self.route_def = get_route(route)
        self.route, self.num_steps = self.route_def.name, int(num_steps)
        self.model = amc_torch.load(export_dir)
        self.export_dir = Path(export_dir)
        self._tmp = _tmp  # keeps a temporary export directory alive with the backend

    @classmethod
    def from_policy(cls, policy, export_dir: str | Path | None = None) -> TorchBackend:
        """Export an `InferencePolicy`'s params and load them (into a temporary directory when None)."""
        guided = policy.cfg.guidance is not None
        _check_route(policy.route, guided)
        tmp = None
        if export_dir is None:
            tmp = tempfile.TemporaryDirectory(prefix="amc_torch_export_")
            export_dir = tmp.name
        export_checkpoint(policy.params, policy.model, export_dir)
        return cls(export_dir, route=policy.route, num_steps=policy.cfg.num_steps, _tmp=tmp)

    def encode(self, batch: dict, null_batch: dict | None, force: tuple | None):
        import torch

        del null_batch, force  # no guided / ForceVLA route here
        images = {}
        for k, v in batch["image"].items():
            t = torch.from_numpy(np.ascontiguousarray(v))
            images[k] = t.to(torch.float32) / 127.5 - 1.0 if t.dtype == torch.uint8 else t.to(torch.float32)
        masks = {k: torch.from_numpy(np.asarray(v, bool)) for k, v in batch["image_mask"].items()}
        tokens = torch.from_numpy(np.asarray(batch["tokenized_prompt"], np.int32))
        tmask = torch.from_numpy(np.asarray(batch["tokenized_prompt_mask"], bool))
        prefix = self.model.encode(images, masks, tokens, tmask)
        z_m = self.model.amc.coordinates(prefix.query_hidden)["z_M"] if self.model.amc is not None else None
        return prefix, z_m

    def condition(self, prefix, z_m, force: tuple | None, offset: int):
        return self.route_def.condition(self, prefix, z_m, force, offset)  # the route decides what the wrench does

    # ---- the route's kernels (amc_jax.nn.routes.RouteKernels) on the torch port
    def force_correct(self, z_m, force: tuple, offset: int):
        import torch

        slow, fast, valid = (torch.from_numpy(np.ascontiguousarray(x)) for x in force)
        _, z = self.model.force.correct(z_m, slow, fast, valid, torch.tensor([offset], dtype=torch.int32))
        return z

    def refuse(self, prefix, force: tuple):
        raise NotImplementedError("ForceVLA has no torch port (refused when the backend is built)")

    def denoise(self, prefix, z, noise: np.ndarray, rtc_prefix: np.ndarray, offset: int) -> np.ndarray:
        import torch

        x = self.model.denoise(
            prefix, z, torch.from_numpy(np.ascontiguousarray(noise, np.float32)), num_steps=self.num_steps,
            rtc_prefix=torch.from_numpy(np.ascontiguousarray(rtc_prefix, np.float32)),
            rtc_offset=torch.tensor([offset], dtype=torch.int32),
        )  # fmt: skip
        return x.numpy()
