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

import inspect
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import ValidationError

from fusion.errors import FusionError, NumericalError
from fusion.types import Pose2D, SensorFrame, VehicleGeometry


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
                msg = "unknown field (not in the schema; check the spelling)"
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

            if "start" in inspect.signature(make_baselines).parameters:
                self.baselines = dict(make_baselines(geometry, start=start))
            else:
                self.baselines = dict(make_baselines(geometry))
        self.last_pose = start
        self.restarts = 0
        self._covariance_takes: Any = None
        """(flat indices of the pose block and the diagonal, P's shape, pose block
        length) once the fast path of
        :meth:`covariance_lists` was checked against the output's properties; False
        when it does not match them (the properties are used)"""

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

    def covariance_lists(self, output: Any) -> tuple[list[float], list[float]]:
        """``(pose_covariance, covariance_diagonal)`` of a FusionOutput as lists of Python
        floats: the values of its properties, read from its covariance matrix in two
        numpy calls (the properties index it element by element, ~5 us a tick). The fast
        path is checked bit for bit against the properties on the first output, and not
        used if they differ."""
        takes = self._covariance_takes
        P = getattr(output, "covariance", None)
        if takes is None:
            takes = self._covariance_takes = _covariance_takes(output)
        if takes and type(P) is np.ndarray and P.shape == takes[1]:
            both = P.take(takes[0]).tolist()  # the pose block, then the diagonal
            cut = takes[2]
            return both[:cut], both[cut:]
        return list(output.pose_covariance), list(output.covariance_diagonal)


def _covariance_takes(output: Any) -> tuple[Any, tuple[int, int], int] | bool:
    """The fast path of :meth:`Estimators.covariance_lists` for this kind of output, or
    False when it would not give exactly the properties' values."""
    try:
        from fusion.error_model import POSE_INDICES
    except ImportError:
        return False
    P = getattr(output, "covariance", None)
    if type(P) is not np.ndarray or P.ndim != 2 or P.shape[0] != P.shape[1]:
        return False
    n = P.shape[0]
    pose = [i * n + j for i in POSE_INDICES for j in POSE_INDICES]
    flat = np.array(pose + [i * n + i for i in range(n)], dtype=np.intp)
    both = P.take(flat).tolist()
    fast = (both[: len(pose)], both[len(pose) :])
    slow = (list(output.pose_covariance), list(output.covariance_diagonal))
    same = all(
        len(a) == len(b) and list(map(float.hex, a)) == list(map(float.hex, map(float, b)))
        for a, b in zip(fast, slow, strict=True)
    )
    return (flat, (n, n), len(pose)) if same else False
