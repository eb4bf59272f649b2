"""`python -m amc_jax.serve --checkpoint DIR [--port 8000] [--backend jax|torch] [--set key=value ...]`.

Serves a trained checkpoint (a stage work dir, its `checkpoints/` dir or one step dir) over websockets with openpi's
wire protocol; everything it needs comes from the checkpoint's assets. `--set` overrides `ServeConfig`
(amc_jax.serve.server), e.g. `--set num_steps=5 --set use_force=false --set dtype=float32
--set optional_cameras=[observation.images.left_wrist]`. Message fields: `amc_jax/serve/__init__.py`, the README.
"""

if __name__ == "__main__":  # first of all: a SIGTERM during the imports, the build or the warm-up ends with rc 75
    from amc_jax import entry as _entry

    _entry.exit_on_startup_signals("python -m amc_jax.serve", when="during start-up, before serving")

import argparse  # noqa: E402
import logging
import sys

import amc_jax._env  # noqa: F401  (CPU XLA flag before jax is imported)
from amc_jax import _env
from amc_jax.config import apply_overrides
from amc_jax.serve.server import BACKENDS
from amc_jax.serve.server import ServeConfig
from amc_jax.serve.server import run


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m amc_jax.serve", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True, help="stage work dir, its checkpoints/ dir, or one step dir")
    p.add_argument("--port", type=int, default=None, help="TCP port (default 8000; 0: any free port, printed)")
    p.add_argument("--host", default=None, help="interface to bind (default 0.0.0.0)")
    p.add_argument("--backend", choices=BACKENDS, default=None, help="jax (default) or torch (the amc_torch port)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="ServeConfig override (repeatable)")  # fmt: skip
    args = p.parse_args(argv)
    _env.enable_compilation_cache()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s", force=True)
    cfg = apply_overrides(ServeConfig(), args.overrides)
    flags = {k: v for k, v in (("port", args.port), ("host", args.host), ("backend", args.backend)) if v is not None}
    cfg = apply_overrides(cfg, [f"{k}={v}" for k, v in flags.items()])
    try:
        run(args.checkpoint, cfg)
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
