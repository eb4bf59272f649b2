"""Training metrics sinks: JSONL (one object per logged step), TensorBoard event files, a tqdm bar, loss-curve PNG.

The JSONL file is appended to across resumes; `plot_loss_curves` keeps the last record of each step, so a resumed
run that replays a few steps still plots one curve.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from pathlib import Path

__all__ = ["MetricsLogger", "plot_loss_curves", "read_jsonl"]

log = logging.getLogger(__name__)


class MetricsLogger:
    def __init__(
        self,
        workdir: str | os.PathLike,
        total_steps: int,
        *,
        start_step: int = 0,
        batch_size: int = 1,
        tensorboard: bool = True,
        progress: bool = True,
        desc: str = "train",
        primary: bool | None = None,
    ):
        """`primary` (default: jax.process_index() == 0): only the primary process writes, so a multi-process run on
        a shared work directory logs each step once."""
        if primary is None:
            import jax

            primary = jax.process_index() == 0
        self.primary = primary
        self.workdir = Path(workdir)
        self.jsonl_path = self.workdir / "metrics.jsonl"
        self._jsonl = None
        if not primary:
            tensorboard = progress = False
        else:
            self.workdir.mkdir(parents=True, exist_ok=True)
            self._jsonl = open(self.jsonl_path, "a")  # noqa: SIM115 - closed in close()
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(self.workdir / "tb"))
        self._bar = None
        if progress:
            from tqdm import tqdm

            self._bar = tqdm(total=total_steps, initial=start_step, desc=desc, dynamic_ncols=True, smoothing=0.1)
        self.batch_size = batch_size
        self.total_steps, self.desc = int(total_steps), desc
        self.plot: Path | None = None
        self._last_step, self._last_time = start_step, time.perf_counter()

    def log(self, step: int, metrics: dict[str, float]) -> None:
        """Record host-side scalar metrics at `step` (the number of updates done)."""
        now = time.perf_counter()
        dt = max(now - self._last_time, 1e-9)
        rate = (step - self._last_step) * self.batch_size / dt
        self._last_step, self._last_time = step, now
        rec = {"step": int(step), "time": time.time(), "samples_per_s": rate}
        rec.update({k: float(v) for k, v in metrics.items()})
        if self._jsonl is None:
            return
        self._jsonl.write(json.dumps(rec) + "\n")
        self._jsonl.flush()
        if self._tb is not None:
            for k, v in rec.items():
                if k not in ("step", "time") and math.isfinite(v):
                    self._tb.add_scalar(k, v, step)
        if self._bar is not None:
            self._bar.set_postfix(loss=f"{rec.get('loss', float('nan')):.4g}", sps=f"{rate:.1f}", refresh=False)
        else:  # no bar (progress=false, e.g. a batch job's log file): one line per logged step
            log.info("%s step %d/%d: loss %.4g, %.1f samples/s", self.desc, step, self.total_steps,
                     rec.get("loss", float("nan")), rate)  # fmt: skip

    def advance(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def close(self, plot: bool = True) -> Path | None:
        if self._jsonl is None:
            return None
        self._jsonl.close()
        if self._tb is not None:
            self._tb.close()
        if self._bar is not None:
            self._bar.close()
        self.plot = plot_loss_curves(self.jsonl_path, self.workdir / "loss_curves.png") if plot else None
        return self.plot


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """Records of a metrics file, the last one per step, sorted by step."""
    by_step = {}
    with open(path) as f:
        for line in f:
            line = line.strip()
            if line:
                rec = json.loads(line)
                by_step[rec["step"]] = rec
    return [by_step[s] for s in sorted(by_step)]


_NOT_LOSSES = {"step", "time", "samples_per_s", "lr", "grad_norm", "param_norm", "update_norm", "rows_atomic"}


def plot_loss_curves(jsonl: str | os.PathLike, out: str | os.PathLike) -> Path | None:
    """PNG with the total loss and each loss term (log scale) and the learning rate; None if nothing was logged."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = read_jsonl(jsonl)
    if not recs:
        return None
    steps = [r["step"] for r in recs]
    keys = sorted({k for r in recs for k in r} - _NOT_LOSSES - {"force_valid_frac", "cf_gap"})
    fig, (ax, ax_lr) = plt.subplots(1, 2, figsize=(11, 4))
    for k in keys:
        ys = [r.get(k, float("nan")) for r in recs]
        positive = all(y > 0 for y in ys if math.isfinite(y))
        ax.plot(steps, ys, label=k, lw=2.0 if k == "loss" else 1.0)
        if not positive:
            ax.set_yscale("linear")
    if all(r.get(k, 1.0) > 0 for r in recs for k in keys):
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title("loss terms")
    ax.legend(fontsize=7)
    ax_lr.plot(steps, [r.get("lr", float("nan")) for r in recs])
    ax_lr.set_xlabel("step")
    ax_lr.set_title("learning rate")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
