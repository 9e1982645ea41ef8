"""The fleet table on disk: Parquet (pyarrow), one row per log.

A scan writes its rows as parts, ``TABLE.parquet.parts/part-*.parquet`` (each to a
temporary name first, then renamed: a part is whole or absent), and merges them with the
table's earlier rows (``--resume``) into ``TABLE.parquet`` (temporary name, rename), one
row per ``log_key``, the last written winning, sorted by robot and start time.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from services.fleet.errors import FleetClusterError, FleetOutputError, FleetTableError


def pyarrow_module() -> Any:
    """pyarrow, or a one-line error naming the extra."""
    try:
        import pyarrow as pa
    except ImportError:  # pragma: no cover - the fleet extra
        raise FleetClusterError(
            "posd fleet needs pyarrow and dask[distributed]: pip install 'posd[fleet]'"
        ) from None
    return pa


def base_columns() -> dict[str, Any]:
    """The fixed columns and their Arrow types."""
    pa = pyarrow_module()
    counts = pa.map_(pa.string(), pa.int64())
    utc = pa.timestamp("us", tz="UTC")
    return {
        "log_key": pa.string(),  # the run's first file, absolute: the table's key
        "files": pa.list_(pa.string()),
        "n_files": pa.int64(),
        "robot_id": pa.string(),  # mcap.robot_id of the recorded config, else the host
        "host": pa.string(),
        "software": pa.string(),
        "backend": pa.string(),
        "replay_of": pa.string(),  # a posd replay output: the log it replayed
        "start_utc": utc,  # the run's start (metadata wall_at_start_ns), else 1st message
        "end_utc": utc,
        "duration_s": pa.float64(),
        "bytes": pa.int64(),
        "messages": pa.int64(),
        "integrity": pa.string(),  # closed | recovered | damaged | unreadable
        "closed": pa.bool_(),  # every file has its footer
        "messages_lost": pa.int64(),  # in skipped chunks
        "damage": pa.string(),
        "distance_m": pa.float64(),
        "truth_distance_m": pa.float64(),
        "end_point_error_m": pa.float64(),  # against the last /truth/pose, if any
        "ticks": pa.int64(),
        "missed_ticks": pa.int64(),
        "late_ticks": pa.int64(),
        "lateness_p99_ms": pa.float64(),  # the largest of the files' p99
        "dropped_messages": pa.int64(),
        "faults": pa.int64(),
        "fault_causes": counts,
        "changes": pa.int64(),
        "change_causes": counts,
        "replay_config": pa.string(),
        "replay_ticks": pa.int64(),
        "replay_end_point_m": pa.float64(),  # replayed end point from the recorded one
        "replay_max_position_m": pa.float64(),
        "replay_max_heading_rad": pa.float64(),
        "replay_rms_position_m": pa.float64(),
        "replay_changes": pa.int64(),
        "replay_change_causes": counts,
        "replay_error": pa.string(),
        "ok": pa.bool_(),
        "error": pa.string(),
        "error_kind": pa.string(),  # log | scan
        "scan_seconds": pa.float64(),  # the task's wall time
        "scan_cpu_seconds": pa.float64(),  # the task's CPU time (its thread's)
        "worker": pa.string(),  # the Dask worker's address
        "scanned_utc": utc,
    }


def parts_dir(table: Path) -> Path:
    return table.with_name(table.name + ".parts")


def to_arrow(rows: Sequence[dict[str, Any]]) -> Any:
    """The rows as an Arrow table: the fixed columns, then the estimates' (float64)."""
    pa = pyarrow_module()
    base = base_columns()
    extra = sorted({k for r in rows for k in r if k not in base})
    schema = pa.schema([*base.items(), *((k, pa.float64()) for k in extra)])
    return pa.Table.from_pylist([dict(r) for r in rows], schema=schema)


def write_atomic(table: Any, path: Path) -> None:
    import pyarrow.parquet as pq

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        pq.write_table(table, tmp)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise FleetOutputError(f"{path}: cannot write: {exc.strerror or exc}") from None


def write_part(table_path: Path, rows: Sequence[dict[str, Any]]) -> Path:
    folder = parts_dir(table_path)
    try:
        folder.mkdir(exist_ok=True)
    except OSError as exc:
        raise FleetOutputError(f"{folder}: cannot create: {exc.strerror or exc}") from None
    path = folder / f"part-{time.time_ns()}-{os.getpid()}.parquet"
    write_atomic(to_arrow(rows), path)
    return path


def read_parquet(path: Path) -> Any:
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path)
    except FileNotFoundError:
        raise FleetTableError(f"{path}: no such table") from None
    except OSError as exc:
        raise FleetTableError(f"{path}: cannot read: {exc}") from None
    except ValueError as exc:  # pyarrow.ArrowInvalid
        raise FleetTableError(
            f"{path}: not a Parquet table ({' '.join(str(exc).split())})"
        ) from None


def read_table(path: Path) -> Any:
    """A fleet table, checked for the columns posd writes."""
    table = read_parquet(path)
    missing = [
        c for c in ("log_key", "robot_id", "start_utc", "error") if c not in table.column_names
    ]
    if missing:
        raise FleetTableError(f"{path}: not a posd fleet table (no column {', '.join(missing)})")
    return table


def pieces(table_path: Path, *, with_table: bool) -> list[Any]:
    """The table (``with_table``, if it exists) and its parts, oldest first."""
    out = []
    if with_table and table_path.exists():
        out.append(read_table(table_path))
    folder = parts_dir(table_path)
    if folder.is_dir():
        for part in sorted(folder.glob("part-*.parquet"), key=lambda p: p.name):
            out.append(read_table(part))
    return out


def merge(tables: Sequence[Any]) -> Any:
    """One table, one row per ``log_key`` (the last one of it), sorted by robot, start."""
    pa = pyarrow_module()
    if not tables:
        return to_arrow([])
    table = pa.concat_tables([to_arrow([]), *tables], promote_options="permissive")
    last: dict[str, int] = {}
    for i, key in enumerate(table.column("log_key").to_pylist()):
        last[key] = i
    table = table.take(sorted(last.values()))
    return table.sort_by(
        [("robot_id", "ascending"), ("start_utc", "ascending"), ("log_key", "ascending")]
    )


def finish(table_path: Path, *, with_table: bool) -> Any:
    """Merge the parts (and the table, ``with_table``) into the table; remove the parts."""
    merged = merge(pieces(table_path, with_table=with_table))
    write_atomic(merged, table_path)
    shutil.rmtree(parts_dir(table_path), ignore_errors=True)
    return merged
