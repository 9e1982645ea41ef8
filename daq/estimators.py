"""The one place the daemon touches the fusion package's API (an adapter).

Contract used (fusion issue):
- ``fusion.error_model.ErrorModelParams``: pydantic model of the config's ``[fusion]`` table.
- ``fusion.error_model.ErrorModelFilter(geometry, params=None, start=None)`` with
  ``.step(frame: SensorFrame) -> FusionOutput`` (pose, speed_mps, yaw_rate_rps,
  error_names/error_estimates, state_names/covariance_diagonal, statuses, events).
- ``fusion.baselines.make_baselines(geometry) -> dict[str, Estimator]``, each with
  ``.step(frame) -> Pose2D``.

A :class:`fusion.errors.FusionError` from a step never stops the daemon: it is reported,
and after a numerical failure the filter is restarted from its last good pose.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
from pydantic import ValidationError

from fusion.errors import FusionError, NumericalError
from fusion.types import Pose2D, SensorFrame, VehicleGeometry
from hal.config import sibling_fields


class FusionConfigError(ValueError):
    """The ``[fusion]`` table does not validate."""


def _params_model() -> Any:
    from fusion.error_model import ErrorModelParams

    return ErrorModelParams


def validate_fusion_params(doc: dict[str, Any]) -> Any:
    """``[fusion]`` -> ErrorModelParams, or FusionConfigError naming ``fusion.<field>``."""
    model = _params_model()
    try:
        return model.model_validate(dict(doc))
    except ValidationError as exc:
        lines = []
        for err in exc.errors(include_url=False):
            where = "fusion" + "".join(
                f"[{p}]" if isinstance(p, int) else f".{p}" for p in err["loc"]
            )
            value = err.get("input")
            shown = "" if isinstance(value, dict | list) else f" = {value!r}"
            msg = err["msg"]
            if err["type"] == "extra_forbidden":
                loc = tuple(err["loc"])
                near = difflib.get_close_matches(str(loc[-1]), sibling_fields(model, loc), n=1)
                msg = (
                    f"unknown field; did you mean fusion.{near[0]}?"
                    if near
                    else "unknown field (not in the schema; check the spelling)"
                )
            lines.append(f"{where}{shown}: {msg}")
        raise FusionConfigError("\n".join(lines)) from None


def fusion_params_document(doc: dict[str, Any]) -> dict[str, Any]:
    """The effective ``[fusion]`` table (defaults filled in), JSON/TOML-able."""
    params = validate_fusion_params(doc)
    dumped: dict[str, Any] = params.model_dump(mode="json", exclude_none=True)
    return dumped


@dataclass(frozen=True, slots=True)
class StepResult:
    """What one tick of fusion produced (None fields when the step failed)."""

    output: Any | None
    """fusion.error_model.FusionOutput"""
    baselines: dict[str, Pose2D]
    error: str = ""
    """why the filter step failed ('' when it did not)"""


class Estimators:
    """The error-model filter and the baselines, stepped together once per tick."""

    def __init__(
        self,
        geometry: VehicleGeometry,
        fusion_doc: dict[str, Any],
        start: Pose2D,
        *,
        baselines: bool = True,
    ) -> None:
        from fusion.error_model import ErrorModelFilter

        self.geometry = geometry
        self.params = validate_fusion_params(fusion_doc)
        self._filter_cls = ErrorModelFilter
        self.filter = ErrorModelFilter(geometry, self.params, start)
        self.baselines: dict[str, Any] = {}
        if baselines:
            from fusion.baselines import make_baselines

            self.baselines = dict(make_baselines(geometry, start=start))
        self.last_pose = start
        self.restarts = 0

    def step(self, frame: SensorFrame) -> StepResult:
        poses: dict[str, Pose2D] = {}
        for name, estimator in self.baselines.items():
            try:
                poses[name] = estimator.step(frame)
            except FusionError:
                continue  # a baseline's failure is visible as a missing pose
        try:
            output = self.filter.step(frame)
        except NumericalError as exc:
            self.restarts += 1
            pose = Pose2D(
                frame.t_ns, self.last_pose.x_m, self.last_pose.y_m, self.last_pose.theta_rad
            )
            self.filter = self._filter_cls(self.geometry, self.params, pose)
            return StepResult(None, poses, f"{type(exc).__name__}: {exc} (filter restarted)")
        except FusionError as exc:
            return StepResult(None, poses, f"{type(exc).__name__}: {exc}")
        pose = output.pose
        if math.isfinite(pose.x_m) and math.isfinite(pose.y_m) and math.isfinite(pose.theta_rad):
            self.last_pose = pose
        return StepResult(output, poses)


def covariance_lists(output: Any) -> tuple[list[float], list[float]]:
    """``(pose_covariance, covariance_diagonal)`` of a FusionOutput as lists of Python
    floats, a non-finite one 0.0 (:func:`daq.messages.finite_floats`' rule: what the
    ``/estimate/state`` message holds), read from its covariance matrix in one numpy call
    (its properties of the same names index the matrix element by element: ~12 us a tick
    instead of ~1) and checked in one sum."""
    P = output.covariance
    flat, cut = _covariance_indices(P.shape[0])
    both: list[float] = P.take(flat).tolist()
    if not math.isfinite(sum(both)):
        both = [value if math.isfinite(value) else 0.0 for value in both]
    return both[:cut], both[cut:]


@cache
def _covariance_indices(n: int) -> tuple[Any, int]:
    """Flat indices into an n x n covariance of its pose block (row-major), then of its
    diagonal; and the pose block's length."""
    from fusion.error_model import POSE_INDICES

    pose = [i * n + j for i in POSE_INDICES for j in POSE_INDICES]
    return np.array(pose + [i * n + i for i in range(n)], dtype=np.intp), len(pose)
