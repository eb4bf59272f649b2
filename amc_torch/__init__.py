"""amc_torch: PyTorch port of the deployed AMC inference graph; loads an `amc_jax.export` directory, imports no JAX.

model = amc_torch.load("export_dir")          # -> amc_torch.model.AMCPolicy, eval mode, float32
actions = model.sample_actions(images, image_masks, tokens, token_mask, noise, force=..., rtc_prefix=...)
"""

from amc_torch.load import ExportMismatchError
from amc_torch.load import build
from amc_torch.load import load
from amc_torch.model import AMCPolicy

__all__ = ["AMCPolicy", "ExportMismatchError", "build", "load"]
