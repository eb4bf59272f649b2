"""Parameter export for the PyTorch serving port (`amc_torch`): declarative key map, safetensors, manifest."""

from amc_jax.export.export import config_dict
from amc_jax.export.export import export
from amc_jax.export.export import import_tensors
from amc_jax.export.keymap import RULES
from amc_jax.export.keymap import KeyMapError
from amc_jax.export.keymap import apply
from amc_jax.export.keymap import invert
from amc_jax.export.keymap import plan

__all__ = ["RULES", "KeyMapError", "apply", "config_dict", "export", "import_tensors", "invert", "plan"]
