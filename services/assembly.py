"""The one way a config becomes a :class:`daq.pipeline.Pipeline`: the daemon
(:mod:`services.daemon`), ``posd replay`` (:mod:`services.audit.replay`) and the tests
build it here, so that a replay with the recorded config runs the daemon's pipeline.

- channels and tick rate: ``[hal].channels`` and ``daq.rate_hz`` of ``recorded`` (the
  config the raw samples were taken with; the config itself by default);
- geometry: the first ``[vehicle]`` of the configs given, else the backend's nominal one
  (:func:`vehicle_geometry`);
- prefilter, fusion, ``daq.stale_after_ms``, ``daq.baselines``: from ``config``;
- start: :func:`start_pose` (``[start]``, or the truth with ``from_truth``) unless the
  caller has a better one (the daemon's ``[truth]`` file, the replay's recorded start).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from daq.pipeline import RECORDS_ALL, ChannelInfo, Pipeline
from fusion.types import Pose2D, VehicleGeometry
from hal.clock import WallClock
from hal.config import HalConfig
from hal.types import ChannelKind
from services.config import PosdConfig, nominal_geometry


def channel_infos(hal: HalConfig) -> list[ChannelInfo]:
    """What the pipeline needs to know of ``[hal].channels``."""
    return [
        ChannelInfo(
            c.name, c.role, ChannelKind.COUNTER if c.kind == "counter" else ChannelKind.CODE
        )
        for c in hal.channels
    ]


def vehicle_geometry(configs: tuple[PosdConfig, ...], backend: object) -> VehicleGeometry | None:
    """The ``[vehicle]`` of the first of ``configs`` that has one, else ``backend``'s
    nominal geometry (:func:`services.config.nominal_geometry`); None without either."""
    for cfg in configs:
        if cfg.vehicle is not None:
            return cfg.vehicle.geometry()
    return nominal_geometry(backend)


def start_pose(config: PosdConfig, t_ns: int, truth: Any = None) -> Pose2D:
    """``[start]`` at ``t_ns``; with ``from_truth``, ``truth``'s pose (anything with
    ``x_m``, ``y_m``, ``theta_rad``) when there is one."""
    start = config.start
    if start.from_truth and truth is not None:
        return Pose2D(t_ns, truth.x_m, truth.y_m, truth.theta_rad)
    return Pose2D(t_ns, start.x_m, start.y_m, start.theta_rad)


def build_pipeline(
    config: PosdConfig,
    *,
    start: Pose2D,
    wall: WallClock,
    geometry: VehicleGeometry,
    recorded: PosdConfig | None = None,
    code_label: str = "adc",
    has_truth: bool = False,
    has_can: bool = False,
    on_diagnostic: Callable[[int, str], None] | None = None,
    records: str = RECORDS_ALL,
) -> Pipeline:
    """The pipeline of ``config`` (see the module docstring); ``recorded``: the config
    whose channels and tick rate the samples have (a replay's recorded one)."""
    rec = config if recorded is None else recorded
    return Pipeline(
        channels=channel_infos(rec.hal),
        code_label=code_label,
        geometry=geometry,
        start=start,
        fusion_doc=config.fusion,
        prefilter=config.prefilter.settings(),
        wall=wall,
        period_ns=rec.daq.period_ns,
        stale_after_ns=config.daq.stale_after_ns,
        has_truth=has_truth,
        has_can=has_can,
        baselines=config.daq.baselines,
        on_diagnostic=on_diagnostic,
        records=records,
    )
