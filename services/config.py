"""The daemon's configuration: one TOML file validated by pydantic, with environment and
command-line overrides.

Precedence (lowest to highest; each level overrides single fields of the one below):

1. **defaults**: the field defaults of the models below; with no ``--config`` at all the
   built-in virtual robot (``services/virtual_default.toml``, the same robot as
   ``configs/virtual.toml``) provides ``[hal]``.
2. **file**: ``posd run --config FILE`` / ``posd check-config FILE``.
3. **environment**: ``POSD_<SECTION>__<FIELD>[__<SUBFIELD>...]=VALUE``, for deployment
   (systemd ``Environment=`` lines, containers). ``__`` separates path components, names
   are case-insensitive, a list element is addressed by its index
   (``POSD_HAL__CHANNELS__0__STALE_TIMEOUT_S=0.05``). The value is read as a TOML value
   when it parses as one (``50``, ``2.5``, ``true``, ``"text"``, ``[1, 2]``) and as a plain
   string otherwise (``POSD_MCAP__OUT_DIR=/var/log/posd``).
4. **command line**: ``--duration`` (``daq.duration_s``), ``--out`` (``mcap.out_dir``) and
   ``--offline`` (``daq.offline``).

Errors never raise a traceback at the user: :class:`ConfigFileError` carries one line per
problem, ``<source>: <field path> = <value>: <what was expected>``, where the source is
the file, or the environment variable that set the field.
"""

from __future__ import annotations

import copy
import difflib
import math
import os
import re
import socket
import tomllib
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from fusion.types import VehicleGeometry
from hal.config import HalConfig, sibling_fields
from services.emulators import EmulatorConfig
from services.truth import TruthConfig

ENV_PREFIX = "POSD_"
SECTIONS = (
    "hal",
    "vehicle",
    "start",
    "prefilter",
    "fusion",
    "daq",
    "mcap",
    "live",
    "emulator",
    "truth",
)

_STRICT = ConfigDict(extra="forbid", frozen=True)


if TYPE_CHECKING:
    from daq.pipeline import PrefilterSettings


class ConfigFileError(Exception):
    """A configuration that cannot be used; ``str()`` is the user-facing message."""


class VehicleConfig(BaseModel):
    """``[vehicle]``: nominal geometry the estimators assume (fusion.types.VehicleGeometry).
    Leave it out on the virtual robot to use the simulator's nominal geometry."""

    model_config = _STRICT

    wheelbase_m: float = Field(
        ge=0.01,
        le=20.0,
        allow_inf_nan=False,
        description="rear axle to front axle, m; 0.01..20 m (a toy robot to a long truck)",
    )
    track_m: float = Field(
        ge=0.01,
        le=20.0,
        allow_inf_nan=False,
        description="distance between the rear wheels, m (W, Eq. 1); 0.01..20 m (Eq. 1 "
        "divides by it: a denormal track made the heading rate infinite)",
    )
    accel_lever_arm_m: float | None = Field(
        default=None,
        ge=-20.0,
        le=20.0,
        allow_inf_nan=False,
        description="accelerometer x in the body frame, m (default: wheelbase); within "
        "20 m of the rear axle",
    )

    track_sigma_fraction: float = Field(
        default=0.01,
        gt=0.0,
        le=0.5,
        allow_inf_nan=False,
        description="1 sigma tolerance of track_m, as a fraction of it: ~0.01 for a rolling "
        "axle measured between tyre centre lines; a skid-steer's effective track is known "
        "far less well (say why in the config); at most 0.5",
    )

    def geometry(self) -> VehicleGeometry:
        """The estimators' :class:`fusion.types.VehicleGeometry` of this table."""
        lever = self.wheelbase_m if self.accel_lever_arm_m is None else self.accel_lever_arm_m
        return VehicleGeometry(
            wheelbase_m=self.wheelbase_m,
            track_m=self.track_m,
            accel_lever_arm_m=lever,
            track_sigma_fraction=self.track_sigma_fraction,
        )


def nominal_geometry(backend: object) -> VehicleGeometry | None:
    """A backend's own nominal geometry (its ``nominal_geometry()``, or that of its
    ``params``: the virtual robot's SimulatorParams), None if it has none: what the
    estimators assume when the config has no ``[vehicle]`` table."""
    nominal = getattr(backend, "nominal_geometry", None)
    params = getattr(backend, "params", None)
    if not callable(nominal) and params is not None:
        nominal = getattr(params, "nominal_geometry", None)
    if callable(nominal):
        geometry = nominal()
        if isinstance(geometry, VehicleGeometry):
            return geometry
    return None


class StartConfig(BaseModel):
    """``[start]``: the start pose of the estimators (navigation frame)."""

    model_config = _STRICT

    x_m: float = Field(
        default=0.0,
        ge=-1e7,
        le=1e7,
        allow_inf_nan=False,
        description="start x, m; finite and within 10 000 km of the origin (a quarter of "
        "the Earth's circumference; float64 still resolves 2 nm there): -inf made every "
        "fusion step fail",
    )
    y_m: float = Field(
        default=0.0,
        ge=-1e7,
        le=1e7,
        allow_inf_nan=False,
        description="start y, m; finite and within 10 000 km of the origin, as x_m",
    )
    theta_rad: float = Field(
        default=0.0,
        ge=-2.0 * math.pi,
        le=2.0 * math.pi,
        allow_inf_nan=False,
        description="start heading, rad (counter-clockwise from x); finite and within one "
        "turn either way (more is a heading in degrees by mistake; inf was a math domain "
        "error)",
    )
    from_truth: bool = Field(
        default=True,
        description="on a backend with simulated truth, start from the true start pose; "
        "with a [truth] file, from its latest row at or before the first fused tick, the "
        "heading by [truth] start_heading (its orientation; its velocity only above "
        "start_min_speed_mps; bare fixes: the chord over start_chord_m) (services.truth; "
        "the only use of truth by the estimators)",
    )


MIN_CUTOFF_FRACTION = 1e-5
"""the lowest prefilter cutoff, as a fraction of the sampling rate: daq.prefilters'
constant of the same name (tests/test_config_ranges.py checks they agree), here so that
validating a config needs no scipy"""

_CUTOFF = (
    "-3 dB frequency, Hz; between MIN_CUTOFF_FRACTION (1e-5) x daq.rate_hz and the "
    "Nyquist rate daq.rate_hz / 2 (checked when enabled): below 1e-7 x rate_hz the "
    "Butterworth design loses its unit DC gain to rounding, and near 1e-320 Hz it is "
    "singular (LinAlgError); see daq.prefilters"
)


class PrefilterConfig(BaseModel):
    """``[prefilter]``: digital Butterworth low passes (the paper: 2nd order gyro, 4th
    order accelerometer, 30 Hz)."""

    model_config = _STRICT

    enabled: bool = True
    gyro_order: int = Field(default=2, ge=1, le=12, description="Butterworth order, 1..12")
    gyro_cutoff_hz: float = Field(default=30.0, gt=0.0, allow_inf_nan=False, description=_CUTOFF)
    accel_order: int = Field(default=4, ge=1, le=12, description="Butterworth order, 1..12")
    accel_cutoff_hz: float = Field(default=30.0, gt=0.0, allow_inf_nan=False, description=_CUTOFF)
    steering_order: int = Field(default=2, ge=1, le=12, description="Butterworth order, 1..12")
    steering_cutoff_hz: float = Field(
        default=30.0, gt=0.0, allow_inf_nan=False, description=_CUTOFF
    )

    def settings(self) -> PrefilterSettings:
        """The pipeline's prefilter settings (the daemon and ``posd replay`` alike)."""
        from daq.pipeline import PrefilterSettings

        return PrefilterSettings(
            self.enabled,
            self.gyro_order,
            self.gyro_cutoff_hz,
            self.accel_order,
            self.accel_cutoff_hz,
            self.steering_order,
            self.steering_cutoff_hz,
        )


class DaqConfig(BaseModel):
    """``[daq]``: the sampler."""

    model_config = _STRICT

    rate_hz: float = Field(
        default=100.0,
        ge=1.0,
        le=1000.0,
        allow_inf_nan=False,
        description="tick rate, Hz; 1..1000 Hz (below 1 Hz a tick spans metres of travel; "
        "a denormal rate made the tick period infinite)",
    )
    duration_s: float | None = Field(
        default=None,
        gt=0.0,
        le=1e9,
        allow_inf_nan=False,
        description="stop after this long (None: until SIGTERM/SIGINT); at most 1e9 s "
        "(31 years: the run's nanosecond clock stays within 64 bits)",
    )
    late_tolerance_ms: float = Field(
        default=2.0,
        ge=0.0,
        le=60_000.0,
        allow_inf_nan=False,
        description="a tick woken later than this is counted late; at most 60 s",
    )
    stale_after_ms: float | None = Field(
        default=100.0,
        gt=0.0,
        le=3_600_000.0,
        allow_inf_nan=False,
        description="a sample older than this at its tick is marked stale by the daemon "
        "(on top of the HAL's per-channel stale_timeout_s; None: off); at most 1 h",
    )

    @property
    def stale_after_ns(self) -> int | None:
        """``stale_after_ms`` in integer nanoseconds (None: off)."""
        return None if self.stale_after_ms is None else round(self.stale_after_ms * 1e6)

    hal_timeout_ms: float = Field(
        default=50.0,
        gt=0.0,
        le=60_000.0,
        allow_inf_nan=False,
        description="a backend read_all slower than this is a fault; at most 60 s",
    )
    hal_retry_s: float = Field(
        default=1.0,
        gt=0.0,
        le=3600.0,
        allow_inf_nan=False,
        description="after a device error, wait this long to reopen; at most 1 h",
    )
    offline: bool = Field(
        default=False,
        description="run the ticks back to back without sleeping (simulated or replayed "
        "sources: virtual, a lockstep CAN log or bag replay); needs duration_s unless the "
        "backend replays a recording in lockstep, whose end ends the run",
    )
    hal_thread: Literal["auto", "always"] = Field(
        default="auto",
        description="where Backend.read_all runs: 'always' on the HAL worker thread; "
        "'auto' on the worker thread except for backends that do no device I/O (virtual), "
        "which are read on the sampling path",
    )
    queue_batches: int = Field(
        default=1000,
        ge=10,
        le=1_000_000,
        description="MCAP queue bound, in ticks (batches of messages); 10..10^6 (10^6 "
        "batches of a few kB are GBs of memory)",
    )
    baselines: bool = Field(default=True, description="also run the baseline estimators")
    realtime_priority: int | None = Field(
        default=None,
        ge=1,
        le=99,
        description="SCHED_FIFO priority for the daemon's threads (needs CAP_SYS_NICE; "
        "under systemd prefer CPUSchedulingPolicy=fifo); None: the normal scheduler",
    )
    gil_switch_interval_ms: float = Field(
        default=1.0,
        ge=0.001,
        le=1000.0,
        allow_inf_nan=False,
        description="sys.setswitchinterval: bounds how long the writer thread can hold "
        "the GIL before the sampling thread gets it back; 0.001..1000 ms (CPython keeps "
        "it in microseconds: less is 0)",
    )

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)


def _default_robot_id() -> str:
    """The host name, as a valid ``mcap.robot_id`` (other characters become ``-``)."""
    name = re.sub(r"[^A-Za-z0-9_.:\-]", "-", socket.gethostname())[:128]
    return name.lstrip("_.:-") or "robot"


class McapConfig(BaseModel):
    """``[mcap]``: the log files."""

    model_config = _STRICT

    out_dir: str = Field(default="logs", description="directory of the MCAP files")
    robot_id: str = Field(
        default_factory=_default_robot_id,
        min_length=1,
        max_length=128,
        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:\-]*$",
        description="the robot's name in the fleet (recorded in every file's metadata, "
        "the config's; posd fleet groups by it); default the host name",
    )
    prefix: str = Field(default="posd", pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
    rotate_mb: float | None = Field(
        default=256.0,
        ge=0.01,
        le=1_000_000.0,
        allow_inf_nan=False,
        description="start a new file past this size, MiB; 0.01 MiB..1 TiB",
    )
    rotate_minutes: float | None = Field(
        default=10.0,
        ge=0.01,
        le=525_600.0,
        allow_inf_nan=False,
        description="start a new file after this long, minutes; 0.6 s..1 year. An open "
        "file's summary (one chunk index per flush, ~2.0 KiB with the message indexes "
        "of 19 channels) stays in memory until it closes: 10 minutes at 2 flushes/s hold "
        "2.4 MiB, an hour 14 MiB (bench.memtrace)",
    )
    flush_interval_s: float = Field(
        default=0.5,
        ge=0.001,
        le=1.0,
        allow_inf_nan=False,
        description="close the chunk and flush at least this often; 1 ms..1 s",
    )
    chunk_size_kb: int = Field(
        default=1024, ge=1, le=1_048_576, description="close a chunk past this size; <= 1 GiB"
    )
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    fsync: bool = Field(default=False, description="fsync after every flush")


class LiveConfig(BaseModel):
    """``[live]``: the Foxglove WebSocket server of the live view (services/live.py)."""

    model_config = _STRICT

    enabled: bool = Field(default=True, description="serve the live view while running")
    host: str = Field(
        default="127.0.0.1",
        description="address to listen on: an IP address or 'localhost'; the default, "
        "loopback, keeps the view on the robot PC (any other address only when set here)",
    )
    port: int = Field(
        default=8765,
        ge=0,
        le=65535,
        description="TCP port, 0..65535 (8765: Foxglove's default; 0: any free port); a "
        "port in use is a warning and the run goes on without the live view",
    )
    backlog_messages: int = Field(
        default=1024,
        ge=16,
        le=1_000_000,
        description="messages queued per client before its oldest are dropped (a slow "
        "client loses messages, never ticks); 16..10^6 (10^6 messages of ~1 kB are a GB "
        "per client)",
    )

    @field_validator("host")
    @classmethod
    def _ip_or_localhost(cls, value: str) -> str:
        import ipaddress

        if value == "localhost":
            return value
        try:
            ipaddress.ip_address(value)
        except ValueError:
            raise ValueError(
                "expected an IP address (e.g. 127.0.0.1, ::1, 0.0.0.0) or 'localhost'"
            ) from None
        return value


class PosdConfig(BaseModel):
    """The whole file."""

    model_config = _STRICT

    hal: HalConfig
    vehicle: VehicleConfig | None = None
    start: StartConfig = StartConfig()
    prefilter: PrefilterConfig = PrefilterConfig()
    fusion: dict[str, Any] = Field(
        default_factory=dict,
        description="fusion.error_model.ErrorModelParams (validated by the fusion package)",
    )
    daq: DaqConfig = DaqConfig()
    mcap: McapConfig = McapConfig()
    live: LiveConfig = LiveConfig()
    emulator: EmulatorConfig | None = Field(
        default=None, description="a simulated device the daemon starts (development, CI)"
    )
    truth: TruthConfig | None = Field(
        default=None, description="a ground-truth file for /truth/pose and the start pose"
    )

    @model_validator(mode="after")
    def _prefilter_below_nyquist(self) -> PosdConfig:
        nyquist = self.daq.rate_hz / 2.0
        lowest = MIN_CUTOFF_FRACTION * self.daq.rate_hz
        for name in ("gyro_cutoff_hz", "accel_cutoff_hz", "steering_cutoff_hz"):
            value = getattr(self.prefilter, name)
            if self.prefilter.enabled and not value < nyquist:
                raise ValueError(
                    f"prefilter.{name}={value} must be below the Nyquist rate "
                    f"{nyquist} Hz of daq.rate_hz={self.daq.rate_hz}"
                )
            if self.prefilter.enabled and not value >= lowest:
                raise ValueError(
                    f"prefilter.{name}={value} must be at least {lowest:g} Hz "
                    f"({MIN_CUTOFF_FRACTION:g} x daq.rate_hz={self.daq.rate_hz}): lower, the "
                    "Butterworth design is lost to rounding"
                )
        return self


# -- loading -------------------------------------------------------------------------


def default_document() -> dict[str, Any]:
    """The built-in virtual robot (what ``posd run`` uses without ``--config``)."""
    text = resources.files("services").joinpath("virtual_default.toml").read_text()
    return tomllib.loads(text)


def read_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigFileError(f"{path}: no such config file") from None
    except IsADirectoryError:
        raise ConfigFileError(f"{path}: is a directory, not a config file") from None
    except OSError as exc:
        raise ConfigFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigFileError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigFileError(f"{path}: not UTF-8 text: {exc}") from None


def _parse_env_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


PROCESS_VARIABLES: tuple[str, ...] = ("POSD_TEST_STALL_HAL_READ",)
"""``POSD_`` variables meant for the process rather than the config (valid, not
overrides): the daemon's test-only stall hook (services.daemon.TEST_STALL_ENV; the
tests check the two agree)"""

_ENV_SYNTAX = (
    "config variables are POSD_<SECTION>__<FIELD>[__<SUBFIELD>...], '__' between the parts"
)


def valid_env_names(doc: Mapping[str, Any] | None = None) -> list[str]:
    """Every ``POSD_`` variable name posd knows, for suggestions: a field of each section
    (and the backend options and each channel of ``doc``, with its calibration), and the
    process's own."""
    from fusion.error_model import ErrorModelParams
    from hal.config import (
        CodeCalibrationConfig,
        CodeChannelConfig,
        CounterCalibrationConfig,
        CounterChannelConfig,
    )

    models: dict[str, type[BaseModel]] = {
        "hal": HalConfig,
        "vehicle": VehicleConfig,
        "start": StartConfig,
        "prefilter": PrefilterConfig,
        "fusion": ErrorModelParams,
        "daq": DaqConfig,
        "mcap": McapConfig,
        "emulator": EmulatorConfig,
        "truth": TruthConfig,
    }
    names = list(PROCESS_VARIABLES)
    for section in SECTIONS:
        model = models.get(section)
        fields = list(model.model_fields) if model is not None else []
        names += [f"{ENV_PREFIX}{section}__{f}".upper() for f in fields]
    channel_fields = set(CounterChannelConfig.model_fields) | set(CodeChannelConfig.model_fields)
    calibration_fields = set(CounterCalibrationConfig.model_fields) | set(
        CodeCalibrationConfig.model_fields
    )
    hal = (doc or {}).get("hal")
    options = hal.get("options") if isinstance(hal, Mapping) else None
    if isinstance(options, Mapping):  # the backend's options in the file (free-form)
        for key, value in options.items():
            names.append(f"{ENV_PREFIX}HAL__OPTIONS__{key}".upper())
            if isinstance(value, Mapping):
                names += [f"{ENV_PREFIX}HAL__OPTIONS__{key}__{k}".upper() for k in value]
    channels = hal.get("channels") if isinstance(hal, Mapping) else None
    for i in range(len(channels) if isinstance(channels, list) else 1):
        stem = f"{ENV_PREFIX}HAL__CHANNELS__{i}__"
        names += [f"{stem}{f}".upper() for f in sorted(channel_fields)]
        names += [f"{stem}CALIBRATION__{f}".upper() for f in sorted(calibration_fields)]
    return names


def _unknown_variable(name: str, why: str, doc: Mapping[str, Any] | None) -> ConfigFileError:
    candidates = valid_env_names(doc)
    nearest = difflib.get_close_matches(name.upper(), candidates, n=1, cutoff=0.0)
    hint = nearest[0] if nearest else candidates[0]
    return ConfigFileError(f"{name} (environment): {why}, nearest valid: {hint} ({_ENV_SYNTAX})")


def env_overrides(
    environ: Mapping[str, str], doc: Mapping[str, Any] | None = None
) -> list[tuple[str, tuple[str | int, ...], Any]]:
    """(variable, path, value) for every ``POSD_<SECTION>__...`` variable (sorted).

    Any other ``POSD_`` variable (names are case-insensitive) is a
    :class:`ConfigFileError` naming it and the nearest valid name (difflib), except the
    :data:`PROCESS_VARIABLES`: a one-underscore typo (``POSD_MCAP_OUT_DIR``) used to be
    ignored, leaving the file's value in force. ``doc``: the document the overrides go
    into (its channels, for the suggestions)."""
    found = []
    for name in sorted(environ):
        if not name.upper().startswith(ENV_PREFIX):
            continue
        if name.upper() in PROCESS_VARIABLES:
            continue  # the process's, not the config's
        rest = name[len(ENV_PREFIX) :]
        if "__" not in rest:
            raise _unknown_variable(name, "unknown variable", doc)
        parts = [p.lower() for p in rest.split("__")]
        if parts[0] not in SECTIONS:
            raise _unknown_variable(
                name,
                f"unknown config section {parts[0]!r} (one of {', '.join(SECTIONS)})",
                doc,
            )
        if any(not p for p in parts):
            raise ConfigFileError(f"{name}: empty path component (use single '__' separators)")
        path: tuple[str | int, ...] = tuple(int(p) if p.isdigit() else p for p in parts)
        found.append((name, path, _parse_env_value(environ[name])))
    return found


def _set_path(doc: dict[str, Any], path: tuple[str | int, ...], value: Any, origin: str) -> None:
    node: Any = doc
    for depth, key in enumerate(path[:-1]):
        nxt = path[depth + 1]
        if isinstance(key, int):
            if not isinstance(node, list) or key >= len(node):
                where = ".".join(str(p) for p in path[: depth + 1])
                raise ConfigFileError(f"{origin}: {where}: no such list element")
            node = node[key]
        else:
            if not isinstance(node, dict):
                raise ConfigFileError(f"{origin}: {key}: parent is not a table")
            if key not in node:
                node[key] = [] if isinstance(nxt, int) else {}
            node = node[key]
    last = path[-1]
    if isinstance(last, int):
        if not isinstance(node, list) or last >= len(node):
            raise ConfigFileError(f"{origin}: no such list element {last}")
        node[last] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise ConfigFileError(f"{origin}: {last}: parent is not a table")


def _format_loc(loc: tuple[int | str, ...]) -> str:
    path = ""
    for part in loc:
        if isinstance(part, int):
            path += f"[{part}]"
        elif part in ("counter", "code") and path.endswith("]"):
            continue  # pydantic's discriminated-union tag
        else:
            path += f".{part}" if path else str(part)
    return path


def _origin_of(path: str, env_paths: dict[str, str], source: str) -> str:
    for dotted, var in env_paths.items():
        if path == dotted or path.startswith(dotted + ".") or path.startswith(dotted + "["):
            return f"{var} (environment)"
    return source


def format_errors(
    exc: ValidationError,
    *,
    source: str,
    env_paths: dict[str, str] | None = None,
    model: type[BaseModel] | None = None,
) -> str:
    """One line per problem: where it came from, the field, its value, what is wrong (an
    unknown field with the nearest known one of ``model``, the validated one, when given)."""
    lines = []
    for err in exc.errors(include_url=False):
        where = _format_loc(tuple(err["loc"])) or "(top level)"
        value = err.get("input")
        shown = "" if isinstance(value, dict | list) else f" = {value!r}"
        origin = _origin_of(where, env_paths or {}, source)
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown field (not in the schema; check the spelling)"
            loc = tuple(err["loc"])
            siblings = sibling_fields(model, loc) if model is not None else []
            nearest = difflib.get_close_matches(str(loc[-1]), siblings, n=1)
            if nearest:
                msg = f"unknown field; did you mean {_format_loc((*loc[:-1], nearest[0]))}?"
        lines.append(f"{origin}: {where}{shown}: {msg}")
    return "\n".join(lines)


def load_config(
    path: str | os.PathLike[str] | None = None,
    *,
    environ: Mapping[str, str] | None = None,
    cli: Mapping[str, Any] | None = None,
) -> PosdConfig:
    """Build the effective config: defaults < file < environment < CLI overrides.

    cli: dotted path -> value, e.g. ``{"daq.duration_s": 15, "mcap.out_dir": "logs"}``
        (None values are ignored).
    Raises :class:`ConfigFileError` with one line per problem.
    """
    environ = os.environ if environ is None else environ
    if path is None:
        doc = default_document()
        source = "built-in virtual config"
    else:
        doc = read_toml(path)
        source = str(path)
        if not isinstance(doc.get("hal"), dict):
            raise ConfigFileError(f"{source}: hal: missing [hal] table (the backend and channels)")
    doc = copy.deepcopy(doc)
    env_paths: dict[str, str] = {}
    for var, env_path, value in env_overrides(environ, doc):
        _set_path(doc, env_path, value, var)
        env_paths[_format_loc(env_path)] = var
    for dotted, value in (cli or {}).items():
        if value is None:
            continue
        parts: tuple[str | int, ...] = tuple(dotted.split("."))
        _set_path(doc, parts, value, f"command line ({dotted})")
        env_paths[dotted] = f"command line --{_CLI_FLAGS.get(dotted, dotted)}"
    try:
        config = PosdConfig.model_validate(doc)
    except ValidationError as exc:
        raise ConfigFileError(
            format_errors(exc, source=source, env_paths=env_paths, model=PosdConfig)
        ) from None
    _validate_plugins(config, source, env_paths)
    return config


_CLI_FLAGS = {"daq.duration_s": "duration", "mcap.out_dir": "out", "daq.offline": "offline"}


_LEADING_FIELD = re.compile(r"^([A-Za-z_]\w*(?:\.[A-Za-z_]\w*|\[\d+\])*)(?= = |: )")
"""the dotted field a plugin's error line starts with (``fusion.gyro_bias_rw = ...``)"""


def _attributed(text: str, source: str, env_paths: dict[str, str]) -> str:
    """A plugin's error (one problem per line) with each line's origin in front, as
    :func:`format_errors` writes them: the environment variable or flag that set the field
    the line names, else the file (``POSD_FUSION__GYRO_BAIS_RW`` was reported as the
    config file's)."""
    lines = []
    for line in text.splitlines():
        field = _LEADING_FIELD.match(line)
        origin = source if field is None else _origin_of(field.group(1), env_paths, source)
        lines.append(f"{origin}: {line}")
    return "\n".join(lines)


def _validate_plugins(config: PosdConfig, source: str, env_paths: dict[str, str]) -> None:
    """Validate what other packages own (backend options, fusion params) without opening
    any device."""
    from hal.errors import HalError
    from hal.registry import create_backend, validate_backend_options

    try:
        validate_backend_options(config.hal)
        # construct (never open) the backend: the files its options name (a DBC, a
        # scenarios file) are read here, so a missing one is a config error, not a crash
        backend = create_backend(config.hal)
    except HalError as exc:
        raise ConfigFileError(_attributed(str(exc), source, env_paths)) from None
    replay = backend.replay_mode()
    if config.daq.offline and replay == "timed":
        raise ConfigFileError(
            f"{source}: daq.offline = true with a recording replayed at its recorded pace: "
            "the ticks would outrun it; set the backend's lockstep = true (e.g. "
            "POSD_HAL__OPTIONS__LOCKSTEP=true, or POSD_HAL__OPTIONS__REPLAY__LOCKSTEP=true "
            "for a CAN log) or run in real time"
        )
    if config.daq.offline and config.daq.duration_s is None and replay != "lockstep":
        raise ConfigFileError(
            f"{source}: daq.offline = true needs daq.duration_s (or --duration), unless the "
            "backend replays a recording in lockstep (its end then ends the run)"
        )
    from daq.estimators import FusionConfigError, validate_fusion_params

    try:
        validate_fusion_params(config.fusion)
    except FusionConfigError as exc:
        raise ConfigFileError(_attributed(str(exc), source, env_paths)) from None


# -- printing -------------------------------------------------------------------------


def effective_document(config: PosdConfig) -> dict[str, Any]:
    """The effective config as a plain TOML-able document (None fields left out)."""
    doc = config.model_dump(mode="json", exclude_none=True)
    from daq.estimators import fusion_params_document
    from hal.registry import validate_backend_options

    doc["fusion"] = fusion_params_document(config.fusion)
    doc["hal"]["options"] = validate_backend_options(config.hal).model_dump(
        mode="json", exclude_none=True
    )
    return doc


_BARE_KEY = re.compile(r"^[A-Za-z0-9_\-]+$")


def _key(name: str) -> str:
    return name if _BARE_KEY.match(name) else _toml_value(name)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
        return f'"{escaped}"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        inner = ", ".join(f"{_key(k)} = {_toml_value(v)}" for k, v in value.items())
        return "{ " + inner + " }" if inner else "{}"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def to_toml(doc: Mapping[str, Any], _prefix: str = "") -> str:
    """A small TOML writer for config documents (tables, arrays of tables, scalars)."""
    lines: list[str] = []
    tables: list[tuple[str, Any]] = []
    for key, value in doc.items():
        is_table_array = (
            isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)
        )
        if isinstance(value, dict) or is_table_array:
            tables.append((key, value))
        else:
            lines.append(f"{_key(key)} = {_toml_value(value)}")
    out = "\n".join(lines)
    for key, value in tables:
        name = f"{_prefix}{_key(key)}"
        if isinstance(value, dict):
            body = to_toml(value, name + ".")
            out += f"\n\n[{name}]\n{body}" if out else f"[{name}]\n{body}"
        else:
            for item in value:
                body = to_toml(item, name + ".")
                out += f"\n\n[[{name}]]\n{body}" if out else f"[[{name}]]\n{body}"
    return out.strip("\n") if not _prefix else out
