"""Frame checks and raw-integer decoding (cantools, ``scaling=False``).

:class:`FrameDecoder` decodes only the configured messages, after checking what python-can
does not (its slcan parser takes the DLC digit on trust and hands over however many data
bytes the line held): no remote frame ('remote_frame'), an ID of the DBC in the right
standard/extended format ('unknown_id') that a channel uses ('unmapped'), ``len(data)``
and the DLC both equal to the DBC length ('wrong_dlc'), decodable bit fields
('decode_error'). Each failure raises a :class:`hal.can.errors.FrameError` whose
``condition`` is the name the backend counts it under.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import can
from cantools.database.can import Database, Message

from hal.can.errors import FrameError, UnknownFrameError, WrongLengthError


class UnmappedFrameError(FrameError):
    """The frame is in the DBC but no configured channel uses it."""

    condition = "unmapped"


class RemoteFrameError(FrameError):
    """A remote (RTR) frame carries no data."""

    condition = "remote_frame"


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    """One decoded data frame: raw integers of every signal of its message."""

    frame_id: int
    message: str
    raw: dict[str, int]


class FrameDecoder:
    """Checks and decodes frames of the messages in ``frame_ids`` (all of the DBC's when
    None) to raw integers."""

    def __init__(self, db: Database, frame_ids: Iterable[int] | None = None) -> None:
        self.db = db
        known: dict[tuple[int, bool], Message] = {
            (int(m.frame_id), bool(m.is_extended_frame)): m for m in db.messages
        }
        self._known = known
        wanted = None if frame_ids is None else {int(f) for f in frame_ids}
        self._wanted: dict[tuple[int, bool], Message] = {
            key: m for key, m in known.items() if wanted is None or key[0] in wanted
        }

    def decode(self, msg: can.Message) -> DecodedFrame:
        """Decode ``msg`` or raise the FrameError naming what is wrong with it."""
        frame_id = msg.arbitration_id
        if msg.is_remote_frame:
            raise RemoteFrameError(
                f"remote frame 0x{frame_id:X} carries no data", frame_id=frame_id
            )
        key = (frame_id, bool(msg.is_extended_id))
        message = self._wanted.get(key)
        if message is None:
            id_text = f"0x{frame_id:08X}" if msg.is_extended_id else f"0x{frame_id:03X}"
            if key in self._known:
                raise UnmappedFrameError(
                    f"frame {id_text} ({self._known[key].name}) is not used by any channel",
                    frame_id=frame_id,
                )
            raise UnknownFrameError(f"frame ID {id_text} is not in the DBC", frame_id=frame_id)
        data = bytes(msg.data)
        expected = int(message.length)
        if len(data) != expected or msg.dlc != len(data):
            raise WrongLengthError(
                f"frame 0x{frame_id:X} ({message.name}): DLC {msg.dlc} with {len(data)} data "
                f"bytes, the DBC says {expected}",
                frame_id=frame_id,
            )
        try:
            values = message.decode(data, decode_choices=False, scaling=False)
        except Exception as exc:  # cantools raises several unrelated types
            raise FrameError(
                f"frame 0x{frame_id:X} ({message.name}): cannot decode {data.hex()}: {exc}",
                frame_id=frame_id,
            ) from exc
        if not isinstance(values, dict):
            raise FrameError(f"frame 0x{frame_id:X}: container messages are not supported")
        raw = {str(name): int(value) for name, value in values.items()}  # type: ignore[arg-type]
        return DecodedFrame(frame_id=frame_id, message=str(message.name), raw=raw)
