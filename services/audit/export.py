"""``posd export``: CSV per topic, or TUM trajectory files.

CSV (``<topic with / as _>.csv``): one row per message, ``log_time_ns`` first, then
``t_s``, seconds since the export's first message (the log's first tick for a posd log,
which logs every topic of a tick at its time: one time column for PlotJuggler and
spreadsheets), then the message's fields flattened (nested objects as ``a.b``, numeric
lists as ``a[0]``, ``a[1]``, ..., an empty list in the first message as one
space-separated column); booleans are ``true``/``false`` (JSON's spelling, not Python's).
The header names carry their units in brackets (``x_m [m]``,
``covariance_diagonal.gyro_bias_residual_rps [(rad/s)^2]``), taken from posd's naming
convention (unit suffixes), the sensor message's own ``unit`` field and the Foxglove
schemas (positions in m, quaternions unitless). The columns are those of the topic's
first message; a later message with other fields keeps them, as JSON, in the last column
``unlisted_fields_json`` (nothing is dropped).

TUM (``<topic>.tum``): ``timestamp tx ty tz qx qy qz qw`` per line, timestamp in seconds
(the message's wall-time stamp), for ``/estimate/pose``, each ``/baseline/*/pose`` and
``/truth/pose`` (the format of the TUM RGB-D benchmark, read by ``evo``).
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path
from typing import Any, TextIO

from services.audit.errors import AuditError, OutputError
from services.audit.mcap_read import McapLog, decode
from services.progress import ProgressBar

_SUFFIX_UNITS = (
    ("_mps2", "m/s^2"),
    ("_mps", "m/s"),
    ("_rps", "rad/s"),
    ("_rad", "rad"),
    ("_ns", "ns"),
    ("_us", "us"),
    ("_ms", "ms"),
    ("_hz", "Hz"),
    ("_m", "m"),
    ("_s", "s"),
)
_ROLE_UNITS = {
    "yaw_rate": "rad/s",
    "accel_x": "m/s^2",
    "accel_y": "m/s^2",
    "steering": "rad",
    "left_wheel": "m/s",
    "right_wheel": "m/s",
}
_DIMENSIONLESS_WORDS = ("scale", "orientation.", "rotation.", "nis", "test_ratio")
EXTRA_COLUMN = "unlisted_fields_json"
TIME_HEADER = ("log_time_ns [ns]", "t_s [s]")


def is_pose_topic(topic: str) -> bool:
    return topic in ("/estimate/pose", "/truth/pose") or (
        topic.startswith("/baseline/") and topic.endswith("/pose")
    )


def file_stem(topic: str) -> str:
    return topic.strip("/").replace("/", "_") or "root"


def _suffix_unit(name: str) -> str | None:
    leaf = name.rsplit(".", 1)[-1].split("[", 1)[0]
    for suffix, unit in _SUFFIX_UNITS:
        if leaf.endswith(suffix):
            return unit
    return None


def column_unit(topic: str, column: str, first: dict[str, Any]) -> str | None:
    """The unit of a flattened column (None: not a physical quantity / not known)."""
    if column == "log_time_ns":
        return "ns"
    if column.startswith("timestamp.") or column.endswith(".timestamp.sec"):
        return "s" if column.endswith("sec") and not column.endswith("nsec") else "ns"
    if column.startswith(("pose.position.", "translation.")):
        return "m"
    if any(w in column for w in _DIMENSIONLESS_WORDS):
        return "1"
    if column.startswith("covariance_diagonal."):
        unit = _suffix_unit(column)
        if unit is None:
            return "1"
        return f"{unit}^2" if "/" not in unit else f"({unit})^2"
    if column.startswith("pose_covariance["):
        # 3x3 of (x, y, theta), row-major
        i = int(column[len("pose_covariance[") : -1])
        row, col = divmod(i, 3)
        return ("m^2", "m^2", "m rad", "m^2", "m^2", "m rad", "m rad", "m rad", "rad^2")[
            3 * row + col
        ]
    if topic.startswith("/sensor/") and column in ("value", "filtered"):
        return str(first.get("unit") or "") or None
    if topic.startswith(("/raw/adc/", "/raw/code/")):
        if column == "value":
            return _ROLE_UNITS.get(str(first.get("role", "")))
        if column == "raw":
            return "code"
    if topic.startswith("/raw/counter/") and column in ("raw", "count"):
        return "counts"
    if column == "tick" or column.endswith("_total") or column == "queue_depth":
        return "1"
    if column.startswith("sensor_errors."):
        return _suffix_unit(column) or "1"
    return _suffix_unit(column)


def flatten_shape(msg: dict[str, Any], prefix: str = "") -> list[tuple[str, tuple[Any, ...]]]:
    """(column, path) pairs of a message; a path step is a key or a list index;
    ``("join",)`` at the end marks a list written as one space-separated column."""
    out: list[tuple[str, tuple[Any, ...]]] = []
    for key, value in msg.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            for col, path in flatten_shape(value, name + "."):
                out.append((col, (key, *path)))
        elif isinstance(value, list):
            if value and all(not isinstance(v, dict | list) for v in value):
                out.extend((f"{name}[{i}]", (key, i)) for i in range(len(value)))
            else:
                out.append((name, (key, "join")))
        else:
            out.append((name, (key,)))
    return out


class _MissingField(Exception):
    pass


def _get(msg: Any, path: tuple[Any, ...]) -> Any:
    cur = msg
    for i, step in enumerate(path):
        if step == "join" and i == len(path) - 1:
            if not isinstance(cur, list):
                raise _MissingField
            return " ".join("" if v is None else json.dumps(v) for v in cur)
        try:
            cur = cur[step]
        except (KeyError, IndexError, TypeError):
            raise _MissingField from None
    if isinstance(cur, dict | list):
        raise _MissingField
    if isinstance(cur, bool):
        return "true" if cur else "false"
    return "" if cur is None else cur


class _CsvTopic:
    def __init__(self, path: Path, topic: str, first: dict[str, Any]) -> None:
        self.path = path
        self.shape = flatten_shape(first)
        self.fh = _open_out(path, "utf-8")
        self.writer = csv.writer(self.fh)
        header = list(TIME_HEADER)
        for col, _path in self.shape:
            unit = column_unit(topic, col, first)
            header.append(f"{col} [{unit}]" if unit else col)
        header.append(EXTRA_COLUMN)
        self.writer.writerow(header)
        self.rows = 0

    def write(self, log_time: int, t_s: float, msg: dict[str, Any]) -> None:
        row: list[Any] = [log_time, t_s]
        for _c, p in self.shape:
            try:
                row.append(_get(msg, p))
            except _MissingField:
                row.append("")
        same = flatten_shape(msg) == self.shape  # else its fields, all of them, as JSON
        row.append("" if same else json.dumps(msg, separators=(",", ":")))
        self.writer.writerow(row)
        self.rows += 1

    def close(self) -> None:
        self.fh.close()


def _tum_line(msg: dict[str, Any]) -> str:
    stamp, p, q = msg["timestamp"], msg["pose"]["position"], msg["pose"]["orientation"]
    values = [float(v) for v in (p["x"], p["y"], p["z"], q["x"], q["y"], q["z"], q["w"])]
    return f"{int(stamp['sec'])}.{int(stamp['nsec']):09d} {' '.join(map(repr, values))}\n"


def _prepare_out_dir(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"--out {out_dir}: cannot create it: {exc.strerror or exc}") from None
    if not out_dir.is_dir() or not os.access(out_dir, os.W_OK | os.X_OK):
        raise OutputError(f"--out {out_dir}: not a writable directory")


def export_log(
    log_path: str | os.PathLike[str],
    *,
    fmt: str,
    topics: list[str] | None,
    out_dir: str | os.PathLike[str],
    progress: bool = False,
) -> list[tuple[Path, int]]:
    """Write the export files; returns ``(path, rows)`` per file written. Only JSON topics
    are exported (a log posd did not write may have others: they are left out)."""
    log = McapLog.open(log_path, full_pass=False)
    if topics:
        log.check_topics(topics)
        selected = list(dict.fromkeys(topics))
        foreign = [t for t in selected if not log.is_json(t)]
        if foreign:
            raise AuditError(
                f"--topic {', '.join(foreign)}: messages not in JSON (encoding "
                f"{log.channel(foreign[0]).message_encoding!r}): only JSON topics are exported"
            )
    else:
        selected = [
            t for t in log.topics() if log.is_json(t) and (fmt == "csv" or is_pose_topic(t))
        ]
        if not selected and fmt == "csv":
            encodings = sorted({c.message_encoding for c in log.channels.values()})
            raise AuditError(
                f"{log.path}: no topic of JSON messages (its messages are "
                f"{', '.join(encodings) or 'none'}): only JSON topics are exported"
            )
    if fmt == "tum":
        bad = [t for t in selected if not is_pose_topic(t)]
        if bad:
            raise AuditError(
                f"--topic {', '.join(bad)}: not a pose topic (tum exports /estimate/pose, "
                "/baseline/*/pose and /truth/pose)"
            )
        if not selected:
            raise AuditError(f"{log.path}: no pose topics to export as TUM")
    elif fmt != "csv":
        raise AuditError(f"--format {fmt!r}: expected csv or tum")
    out = Path(out_dir)
    _prepare_out_dir(out)
    files: dict[str, _CsvTopic | _TumTopic] = {}
    if fmt == "tum":  # every selected pose topic gets its file, with its header line
        for topic in selected:
            files[topic] = _TumTopic(out / f"{file_stem(topic)}.tum", topic, log.path.name)
    t0: int | None = None
    bar = ProgressBar(f"export {log.path.name}") if progress else None
    try:
        for topic, log_time, _pub, payload in log.messages(selected, progress=bar):
            if t0 is None:
                t0 = log_time
            try:
                msg = decode(payload)
                if not isinstance(msg, dict):
                    raise TypeError(f"a JSON {type(msg).__name__}, not an object")
                f = files.get(topic)
                if f is None:
                    f = files[topic] = _CsvTopic(out / f"{file_stem(topic)}.csv", topic, msg)
                f.write(log_time, (log_time - t0) / 1e9, msg)
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                log.bad_message(topic, exc)
    finally:
        for f in files.values():
            f.close()
        if bar is not None:
            bar.finish()
    written = [(f.path, f.rows) for f in files.values()]
    for topic in selected:  # a topic without messages still gets its (empty) file
        if topic not in files:
            path = out / f"{file_stem(topic)}.csv"
            _write_text(path, ",".join(TIME_HEADER) + "\n")
            written.append((path, 0))
    return written


class _TumTopic:
    def __init__(self, path: Path, topic: str, source: str) -> None:
        self.path = path
        self.fh = _open_out(path, "ascii")
        self.fh.write(f"# {topic} from {source}: timestamp tx ty tz qx qy qz qw\n")
        self.rows = 0

    def write(self, _log_time: int, _t_s: float, msg: dict[str, Any]) -> None:
        self.fh.write(_tum_line(msg))
        self.rows += 1

    def close(self) -> None:
        self.fh.close()


def _open_out(path: Path, encoding: str) -> TextIO:
    try:
        return open(path, "w", newline="", encoding=encoding)
    except OSError as exc:
        raise OutputError(f"--out: cannot write {path}: {exc.strerror or exc}") from None


def _write_text(path: Path, text: str) -> None:
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None


def write_json(path: str | os.PathLike[str], doc: Any) -> None:
    _write_text(Path(path), json.dumps(doc, indent=2) + "\n")
