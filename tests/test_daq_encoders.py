"""The one codec of :mod:`daq.messages` (:func:`daq.messages.encode`, orjson): what it
writes reads back as the same values, every record of a pipeline run validates against
its channel's schema, and JSON's missing NaN/inf are null."""

from __future__ import annotations

import json
import math
import typing
from typing import Any

import jsonschema
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daq import messages as m
from daq.pipeline import encoder_for_topic

JSON_VALUES = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(min_value=-(2**63), max_value=2**64 - 1),
        st.floats(allow_nan=False, allow_infinity=False),
        st.text(),
    ),
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(), inner, max_size=4)
    ),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(JSON_VALUES)
def test_encode_reads_back_as_the_same_values(value: Any) -> None:
    data = m.encode(value)
    assert json.loads(data) == value
    if isinstance(value, float):  # every float's bits survive the text
        assert float.hex(json.loads(data)) == float.hex(value)


def test_non_finite_floats_are_null_and_foreign_types_refused() -> None:
    for bad in (math.nan, math.inf, -math.inf):
        assert json.loads(m.encode({"value": bad})) == {"value": None}
    assert m.encode({"v": -0.0}) == b'{"v":-0.0}'
    with pytest.raises(TypeError):
        m.encode({"value": object()})


def test_every_record_of_a_pipeline_run_validates_against_its_schema() -> None:
    from bench.pipeline_cost import _inputs, _pipeline

    cfg, params, ticks = _inputs(3.0)
    pipeline = _pipeline(cfg, params, ticks[0][1])
    validators: dict[str, Any] = {}
    count = 0
    for tick, snapshot in ticks:
        for topic, _t, msg in pipeline.process(tick, snapshot):
            validator = validators.get(topic)
            if validator is None:
                enc = encoder_for_topic(topic)
                assert enc is not None, topic
                validator = validators[topic] = jsonschema.Draft202012Validator(enc.schema)
            doc = json.loads(m.encode(msg))
            validator.validate(doc)
            count += 1
    assert count > 300 * 15
    assert {t.split("/")[1] for t in validators} >= {"raw", "sensor", "estimate", "baseline"}


def test_schemas_come_from_the_classes_and_foxglove_files() -> None:
    from importlib import resources

    for cls in m.POSD_MESSAGES:
        schema = m.encoder_for(cls.schema_name).schema
        assert schema["title"] == cls.schema_name
        assert set(schema["properties"]) == set(cls.__annotations__)
        hints = typing.get_type_hints(cls, include_extras=True)
        optional = {k for k, t in hints.items() if typing.get_origin(t) is typing.NotRequired}
        assert set(schema["required"]) == set(hints) - optional
        with pytest.raises(jsonschema.ValidationError):  # unknown fields are refused
            jsonschema.validate({"unknown": 1}, schema)
    for name, file in (
        (m.POSE_IN_FRAME, "PoseInFrame.json"),
        (m.FRAME_TRANSFORM, "FrameTransform.json"),
        (m.LOG, "Log.json"),
    ):
        text = resources.files("daq.schemas").joinpath(file).read_text()
        assert m.encoder_for(name).schema == json.loads(text)  # verbatim


def test_poses_of_non_finite_numbers_are_zero_not_null() -> None:
    doc = json.loads(m.encode(m.pose_in_frame(10**18, "odom", math.nan, math.inf, math.nan)))
    jsonschema.validate(doc, m.encoder_for(m.POSE_IN_FRAME).schema)
    assert doc["pose"]["position"] == {"x": 0.0, "y": 0.0, "z": 0.0}
    assert doc["pose"]["orientation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
