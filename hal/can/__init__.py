"""CAN bridge backend: signals from a python-can bus decoded with cantools from a DBC
(:mod:`hal.can.backend`), with the robot's MCU emulated (:mod:`hal.can.mcu_emulator`), an
emulated slcan adapter (:mod:`hal.can.slcan_adapter`) and a log replayer
(:mod:`hal.can.replay`). Nothing here imports python-can's interfaces until a bus opens.
"""

from __future__ import annotations

from pathlib import Path

POSD_MCU_DBC: Path = Path(__file__).with_name("posd_mcu.dbc")
"""The robot's own DBC (microcontroller encoder counts, ADC codes, SEQ, TIMESTAMP_US)."""

__all__ = ["POSD_MCU_DBC"]
