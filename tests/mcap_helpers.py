"""Reading MCAP files back in tests with the real ``mcap`` reader."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jsonschema
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from bench.real_daemon import TORN_FILE_ERRORS


@dataclass
class ReadBack:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[tuple[str, Message]] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False
    """the footer was reached (a cleanly finished file)"""
    error: str = ""

    def topics(self) -> set[str]:
        return {c.topic for c in self.channels.values()}

    def by_topic(self, topic: str) -> list[Message]:
        return [msg for t, msg in self.messages if t == topic]

    def decoded(self, topic: str) -> list[dict[str, Any]]:
        return [json.loads(msg.data) for msg in self.by_topic(topic)]

    def schema_of(self, topic: str) -> Schema:
        for c in self.channels.values():
            if c.topic == topic:
                return self.schemas[c.schema_id]
        raise KeyError(topic)


def read_tolerant(path: str | Path) -> ReadBack:
    """Every record up to the end of the file or the first torn record (a file cut short
    by ``kill -9``), with mcap's stream reader (CRCs checked)."""
    out = ReadBack()
    with open(path, "rb") as fh:
        reader = StreamReader(fh, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, Schema):
                    out.schemas[record.id] = record
                elif isinstance(record, Channel):
                    out.channels[record.id] = record
                elif isinstance(record, Message):
                    out.messages.append((out.channels[record.channel_id].topic, record))
                elif isinstance(record, Metadata):
                    out.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    out.complete = True
        except TORN_FILE_ERRORS as exc:
            out.error = f"{type(exc).__name__}: {exc}"
    return out


def validate_all(back: ReadBack) -> int:
    """Validate every JSON message against its channel's JSON Schema; returns the count."""
    validators: dict[int, Any] = {}
    checked = 0
    by_topic = {c.topic: c for c in back.channels.values()}
    for topic, msg in back.messages:
        channel = by_topic[topic]
        assert channel.schema_id != 0, f"{topic} is schemaless"
        schema = back.schemas[channel.schema_id]
        assert schema.encoding == "jsonschema", topic
        validator = validators.get(schema.id)
        if validator is None:
            doc = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(doc)
            validator = validators[schema.id] = jsonschema.Draft202012Validator(doc)
        validator.validate(json.loads(msg.data))
        checked += 1
    return checked
