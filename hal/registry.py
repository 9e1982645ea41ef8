"""Backend registry: names -> ``"module:Class"``, imported lazily (python-can's
``can/interfaces/__init__.py`` model), so a missing optional driver only matters to its
users. Besides :data:`BUILTIN_BACKENDS`, packages register backends in the entry-point
group ``posd.hal.backends`` (``[project.entry-points."posd.hal.backends"]``, ``mybackend =
"mypkg.hal:MyBackend"``); a built-in name wins over an entry point of the same name.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any

from pydantic import BaseModel

from hal.base import Backend
from hal.config import HalConfig, validate_options
from hal.errors import BackendNotFoundError, ConfigError

ENTRY_POINT_GROUP = "posd.hal.backends"

BUILTIN_BACKENDS: dict[str, str] = {
    "virtual": "hal.virtual.backend:VirtualBackend",
    "upp": "hal.upp.backend:UppBackend",
}
"""name -> "module:Class" of the backends shipped with posd (the CAN bridge registers
through the entry point group)."""


def _entry_point_backends() -> dict[str, str]:
    found: dict[str, str] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, ep.value)
    return found


def backend_targets() -> dict[str, str]:
    """Every known backend name -> ``"module:Class"`` (built-ins and entry points)."""
    targets = _entry_point_backends()
    targets.update(BUILTIN_BACKENDS)
    return dict(sorted(targets.items()))


def known_backends() -> list[str]:
    """Sorted names of every registered backend."""
    return list(backend_targets())


def resolve_backend(name: str) -> type[Backend]:
    """Import and return the backend class registered as ``name``: BackendNotFoundError
    (listing the known names) for an unknown name, ConfigError for a target that cannot
    be imported or is not a :class:`hal.base.Backend`."""
    targets = backend_targets()
    target = targets.get(name)
    if target is None:
        raise BackendNotFoundError(
            f"unknown HAL backend {name!r}; known backends: {', '.join(targets) or '(none)'}"
        )
    module_name, _, attr = target.partition(":")
    if not attr:
        raise ConfigError(f"HAL backend {name!r}: target {target!r} is not 'module:Class'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(f"HAL backend {name!r}: cannot import {module_name!r} ({exc})") from exc
    try:
        cls: Any = getattr(module, attr)
    except AttributeError as exc:
        raise ConfigError(f"HAL backend {name!r}: {module_name!r} has no {attr!r}") from exc
    if not (isinstance(cls, type) and issubclass(cls, Backend)):
        raise ConfigError(f"HAL backend {name!r}: {target!r} is not a hal.base.Backend")
    return cls


def validate_backend_options(config: HalConfig) -> BaseModel:
    """Check ``config.options`` against its backend's Options model without opening
    anything (``posd check-config``). Raises ConfigError naming ``hal.options.<field>``."""
    cls = resolve_backend(config.backend)
    return validate_options(cls.Options, config.options)


def create_backend(config: HalConfig) -> Backend:
    """Construct (not open) the configured backend."""
    return resolve_backend(config.backend)(config)


def open_backend(config: HalConfig) -> Backend:
    """Construct and open the configured backend."""
    backend = create_backend(config)
    backend.open()
    return backend
