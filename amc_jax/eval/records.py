"""Raw evaluation records: one gzip-compressed JSON-lines file per protocol run, from which every table is rebuilt.

    records.jsonl.gz   line 1: the header {"schema": SCHEMA, "protocol": P, ...}: the run's policy (checkpoint,
                       route, stage, training budget), the protocol config and whatever is per run, not per unit
                       (codebook separations, counts); then one JSON object per unit:
                         steering     one per intervention (state, arm, mode): displacements and 0/1 outcomes
                         closed_loop  one per trial: final and milestone points, steps, prompts
                         latent       one per (sample, arm) of the balanced sets, and one per mechanism sample
                         force        one per example: suffix weight and per-condition mean squared errors

The tables of a protocol (`summarize` in each protocol module) and of a tier (`amc_jax.eval.report`) are functions of
these records only, so a committed table can always be checked against the records committed beside it
(`experiments/sim_small/collect.py --check`). The schema version changes when a record's meaning changes; readers
refuse other versions with the file named.
"""

from __future__ import annotations

import gzip
import json
import math
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

__all__ = ["FILENAME", "PROTOCOLS", "SCHEMA", "RecordsError", "read_records", "write_records"]

SCHEMA = "amc_jax.eval.records/1"
FILENAME = "records.jsonl.gz"
PROTOCOLS = ("steering", "closed_loop", "latent", "force")


class RecordsError(ValueError):
    """A records file that cannot be read as this schema (wrong version, protocol, or a malformed line)."""


def _plain(x):
    """JSON-able copy: numpy scalars / arrays to Python, tuples to lists, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, np.generic):
        return _plain(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _file(path: str | os.PathLike) -> Path:
    """A path ending in .gz is the file itself; anything else is the run folder holding FILENAME."""
    path = Path(path)
    return path if path.suffix == ".gz" else path / FILENAME


def write_records(path: str | os.PathLike, protocol: str, header: dict, records: Iterable[dict]) -> Path:
    """Write the header line and one line per record into `path` (a run folder, or a .gz file path); gzip with
    mtime 0, so equal content gives equal bytes."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; records exist for {PROTOCOLS}")
    path = _file(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    head = {"schema": SCHEMA, "protocol": protocol, **_plain(dict(header))}
    with open(path, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) as f:
        f.write((json.dumps(head, sort_keys=True) + "\n").encode())
        for r in records:
            f.write((json.dumps(_plain(r), sort_keys=True) + "\n").encode())
    return path


def read_records(path: str | os.PathLike, protocol: str | None = None) -> tuple[dict, list[dict]]:
    """(header, records) of a records file (or of `DIR/records.jsonl.gz`); checks the schema and the protocol."""
    path = _file(path)
    if not path.is_file():
        raise RecordsError(f"no records file at {path}")
    with gzip.open(path, "rt") as f:
        lines = [ln for ln in f.read().splitlines() if ln.strip()]
    if not lines:
        raise RecordsError(f"{path} is empty (no header line)")
    try:
        rows = [json.loads(ln) for ln in lines]
    except json.JSONDecodeError as e:
        raise RecordsError(f"{path}: line {e.lineno} is not JSON: {e}") from e
    head = rows[0]
    if head.get("schema") != SCHEMA:
        raise RecordsError(f"{path}: schema {head.get('schema')!r}, this reader reads {SCHEMA!r}")
    if protocol is not None and head.get("protocol") != protocol:
        raise RecordsError(f"{path}: records of protocol {head.get('protocol')!r}, expected {protocol!r}")
    return head, rows[1:]
