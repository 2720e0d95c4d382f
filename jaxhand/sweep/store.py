"""A sweep's folder on disk and the rows in it.

``sweep.json`` (the config's identity and hash: a folder resumes only the config that
made it), ``rows/*.arrows`` (append-only Arrow IPC logs, one per process run, a record
batch per fitted chunk, fsynced: :class:`RowLog`, read back by :func:`read_rows`, a torn
last batch of a killed run skipped), ``done-pNNN-of-NNN.json`` (a process finished its
share), ``results.parquet`` (written whole, atomically: :func:`write_table_atomic`).

What a row holds is :mod:`jaxhand.sweep.rows`; which rows a grid has is
:mod:`jaxhand.sweep.grid`; merging the logs is :func:`jaxhand.sweep.merge_results`.
"""

from __future__ import annotations

import os
import sys
import time
import uuid
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
from ..errors import ConfigError
from ..files import read_json, write_bytes_atomic, write_json_atomic
from .config import SweepConfig, SweepRefused, config_from_identity, config_hash, config_identity, identity_changes
from .rows import SCHEMA

__all__ = ["RowLog", "read_rows", "write_table_atomic", "prepare_folder", "folder_config", "mark_done",
           "all_done", "SUMMARY_FILES"]

#: The files :func:`jaxhand.sweep.merge_results` writes into a sweep folder.
SUMMARY_FILES = ("results.parquet", "summary.md", "summary.csv")


class RowLog:
    """An append-only Arrow IPC stream ``rows/pNNN-<time>-<random>.arrows`` in a sweep
    folder: one record batch per :meth:`append`, flushed and fsynced, so a killed run
    leaves every finished batch readable (a torn last batch is detected and skipped by
    :func:`read_rows`). ``n``: the rows appended."""

    def __init__(self, out, process: int):
        stamp = f"{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:8]}"
        self.path = Path(out) / "rows" / f"p{process:03d}-{stamp}.arrows"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "xb")
        self._w = pa.ipc.new_stream(self._f, SCHEMA)
        self._sync()
        self.n = 0

    def _sync(self):
        self._f.flush()
        os.fsync(self._f.fileno())

    def append(self, rows: list[dict]):
        if not rows:
            return
        self._w.write_batch(pa.RecordBatch.from_pylist(rows, schema=SCHEMA))
        self._sync()
        self.n += len(rows)

    def close(self):
        """Close the stream; a log that got no rows is removed."""
        try:
            self._w.close()
            self._sync()
        finally:
            self._f.close()
        if self.n == 0:
            self.path.unlink(missing_ok=True)


def _read_log(path: Path):
    """The record batches of one log that read back whole; ``(batches, torn)``."""
    data = path.read_bytes()
    batches, torn = [], False
    try:
        reader = pa.ipc.open_stream(pa.BufferReader(data))
    except (pa.ArrowInvalid, OSError, EOFError):
        return [], bool(data)
    while True:
        try:
            b = reader.read_next_batch()
            b.validate(full=True)
        except StopIteration:
            break
        except (pa.ArrowInvalid, OSError, EOFError, ValueError):
            torn = True
            break
        batches.append(b)
    return batches, torn


def read_rows(out_dir, *, warn=True) -> pa.Table:
    """All rows logged under ``out_dir/rows`` as a ``pyarrow.Table`` (duplicates of a row
    id, e.g. from two processes or an interrupted merge, keep the first)."""
    out_dir = Path(out_dir)
    batches = []
    for p in sorted((out_dir / "rows").glob("*.arrows")):
        b, torn = _read_log(p)
        if torn and warn:
            print(f"note: {p} ends in a torn batch (a killed run); its finished batches are kept", file=sys.stderr)
        batches += b
    tab = pa.Table.from_batches(batches, schema=SCHEMA) if batches else SCHEMA.empty_table()
    if tab.num_rows:
        seen, keep = set(), []
        for i, r in enumerate(tab.column("row_id").to_pylist()):
            if r not in seen:
                seen.add(r)
                keep.append(i)
        if len(keep) < tab.num_rows:
            tab = tab.take(pa.array(keep))
    return tab


def write_table_atomic(path, table: pa.Table) -> Path:
    """Write ``table`` as Parquet to ``path`` atomically (:func:`jaxhand.files.write_bytes_atomic`)."""
    buf = pa.BufferOutputStream()
    pq.write_table(table, buf)
    return write_bytes_atomic(path, buf.getvalue().to_pybytes())


def prepare_folder(cfg: SweepConfig, out, restart: bool) -> dict:
    """Make or reopen the sweep folder ``out`` for ``cfg``; returns its ``sweep.json``.

    A folder of another config raises :class:`SweepRefused` naming the changes, unless
    ``restart``: then its rows, done markers and results are deleted first."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = out / "sweep.json"
    ident = config_identity(cfg)
    h = config_hash(cfg)
    if meta.exists() and not restart:
        old = read_json(meta, what="sweep.json")
        if old.get("hash") != h:
            diff = identity_changes(old.get("config", {}), ident)
            shown = "\n  ".join(diff[:12]) + ("\n  ..." if len(diff) > 12 else "")
            raise SweepRefused(
                f"{out} holds results of a different sweep config (hash {old.get('hash')} != {h}); "
                f"refusing to resume into it. Changes:\n  {shown}\n"
                "Use a new --out folder, or --restart to discard the old results.")
        return old
    if restart:
        for p in [*(out / "rows").glob("*.arrows"), *out.glob("done-*.json"), *(out / f for f in SUMMARY_FILES)]:
            p.unlink(missing_ok=True)
    doc = {"name": cfg.name, "hash": h, "config": ident, "jaxhand_version": __version__, "n_rows": cfg.n_rows,
           "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    write_json_atomic(meta, doc)
    return doc


def folder_config(out) -> SweepConfig:
    """The config a sweep folder was made by (from its ``sweep.json``)."""
    meta = Path(out) / "sweep.json"
    if not meta.exists():
        raise ConfigError(f"{out}: no sweep.json (not a sweep folder)")
    doc = read_json(meta, what="sweep.json")
    return config_from_identity(doc["config"], name=doc.get("name", "sweep"))


def _done_path(out, process: int, n_processes: int) -> Path:
    return Path(out) / f"done-p{process:03d}-of-{n_processes:03d}.json"


def mark_done(out, process: int, n_processes: int, rows: int):
    """Record that ``process`` (of ``n_processes``) finished its share, logging ``rows``."""
    write_json_atomic(_done_path(out, process, n_processes), {"process": process, "rows": rows})


def all_done(out, n_processes: int) -> bool:
    """Whether every one of ``n_processes`` has marked its share done."""
    return all(_done_path(out, i, n_processes).exists() for i in range(n_processes))
