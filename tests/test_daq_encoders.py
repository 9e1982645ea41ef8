"""The specialised per-schema JSON encoders of :mod:`daq.messages`: byte for byte the
generic compact encoder's output (or its exception) for every message, of the builders'
shape or not."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daq import messages as m
from daq.pipeline import encoder_for_topic

SCHEMAS = [
    m.POSE_IN_FRAME,
    m.FRAME_TRANSFORM,
    m.LOG,
    *(model.schema_name for model in m.POSD_MESSAGES),
]

# values of every kind JSON knows, and some it does not
FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(
        [0.0, -0.0, 1e16, 1e-5, 1e-4, 9.999999999999999e15, 5e-324, 1.7976931348623157e308]
    ),
)
INTS = st.one_of(
    st.integers(),
    st.sampled_from([0, -1, 2**53 + 1, 2**63, -(2**63) - 1, 10**30]),
)
TEXT = st.one_of(
    st.text(),
    st.sampled_from(['quote " back \\ slash', "tab\tnl\n\x00\x1f", "é ü 中 🚗", "%s %d %%", "{x}"]),
)
SCALARS = st.one_of(
    FLOATS,
    INTS,
    TEXT,
    st.booleans(),
    st.none(),
    FLOATS.map(np.float64),
)
ANY = st.recursive(
    SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.lists(inner, max_size=3).map(tuple),
        st.dictionaries(st.one_of(TEXT, INTS, st.booleans()), inner, max_size=3),
    ),
    max_leaves=8,
)


def _leaf_strategy(spec: Any) -> st.SearchStrategy[Any]:
    """Values of a field's own type most of the time, anything now and then."""
    base: st.SearchStrategy[Any]
    if spec == "int":
        base = INTS
    elif spec == "float":
        base = FLOATS
    elif spec == "str":
        base = TEXT
    elif spec == "bool":
        base = st.booleans()
    elif spec in ("int?", "float?", "str?"):
        base = st.one_of(st.none(), _leaf_strategy(spec[:-1]))
    elif spec == "any":
        return ANY
    elif isinstance(spec, tuple) and spec[0] == "list":
        base = st.lists(_leaf_strategy(spec[1]), max_size=5)
    elif isinstance(spec, tuple) and spec[0] == "map":
        base = st.dictionaries(TEXT, _leaf_strategy(spec[1]), max_size=5)
    elif isinstance(spec, tuple) and spec[0] == "obj":
        return _message_strategy(spec)
    else:  # pragma: no cover
        raise AssertionError(spec)
    return st.one_of(base, base, base, base, base, base, ANY)


def _message_strategy(spec: Any) -> st.SearchStrategy[Any]:
    fields = spec[1]
    exact = st.fixed_dictionaries({key: _leaf_strategy(sub) for key, sub in fields})

    def reshape(draw_args: tuple[dict[str, Any], int, Any]) -> Any:
        msg, how, extra = draw_args
        if how == 1 and len(msg) > 1:  # keys in another order
            return dict(reversed(list(msg.items())))
        if how == 2 and msg:  # a key missing
            return dict(list(msg.items())[1:])
        if how == 3:  # a key too many
            return {**msg, "extra": extra}
        if how == 4:  # not a dict at all
            return extra
        return msg

    return st.tuples(exact, st.sampled_from([0, 0, 0, 0, 0, 1, 2, 3, 4]), ANY).map(reshape)


def _outcome(encode: Any, message: Any) -> tuple[str, Any]:
    try:
        return "ok", encode(message)
    except (ValueError, TypeError, RecursionError) as exc:
        return type(exc).__name__, None


@pytest.mark.parametrize("schema", SCHEMAS)
def test_encoder_bytes_equal_the_generic_encoder(schema: str) -> None:
    enc = m.encoder_for(schema)
    if enc.fields is None:
        assert enc._encode is m.generic_encode  # nothing to compare
        return
    spec = enc.fields

    @settings(max_examples=250, deadline=None)
    @given(_message_strategy(spec))
    def check(message: Any) -> None:
        assert _outcome(enc.encode, message) == _outcome(m.generic_encode, message)

    check()


COMPILED_SCHEMAS = [name for name in SCHEMAS if m.encoder_for(name).fields is not None]
"""the schemas with a compiled encoder (the others use the generic one: lists and maps of
floats, see daq.messages.encoder_for)"""


@pytest.mark.parametrize("schema", COMPILED_SCHEMAS)
def test_builder_shaped_messages_take_the_specialised_path(schema: str) -> None:
    """A well-formed message (what the builders make) is encoded by the compiled template,
    not by the fallback: counted through the generic encoder it must not reach."""
    enc = m.encoder_for(schema)
    spec = enc.fields
    assert spec is not None

    def sample(node: Any) -> Any:
        if isinstance(node, tuple) and node[0] == "obj":
            return {key: sample(sub) for key, sub in node[1]}
        return (
            {
                "int": -(2**70),
                "float": -0.0,
                "str": 'a "q" \\ é',
                "bool": False,
                "int?": None,
                "float?": 1e-7,
                "str?": None,
                "any": [1, 2.5, None],
            }.get(node, [])
            if not isinstance(node, tuple)
            else []
        )

    message = sample(spec)
    calls: list[Any] = []
    generic = enc._encode.__globals__["_generic"]
    enc._encode.__globals__["_generic"] = lambda msg: calls.append(msg) or generic(msg)
    try:
        assert enc.encode(message) == m.generic_encode(message)
    finally:
        enc._encode.__globals__["_generic"] = generic
    assert calls == []


def test_container_specs_compile_too() -> None:
    """The schemas left to the generic encoder (lists and maps of floats) compile all the
    same, and their compiled encoder gives the generic bytes."""
    for model in (m.StateMessage, m.FusionStatusMessage):
        encode = m.compile_encoder(m.model_fields_spec(model))
        state = {
            "t_ns": 1,
            "tick": 2,
            "x_m": 0.5,
            "y_m": -0.0,
            "theta_rad": 3.0,
            "speed_mps": 0.0,
            "yaw_rate_rps": 1e-300,
            "sensor_errors": {"a": 1.0, "b%": -2.5},
            "covariance_diagonal": {},
            "distance_m": 12.0,
            "pose_covariance": [0.1] * 9,
            "at_rest": False,
        }
        status = {
            "t_ns": 1,
            "tick": 2,
            "source": "zupt",
            "observation": [0.1, None, 2],
            "innovation": [],
            "innovation_variance": [1e-9],
            "nis": None,
            "test_ratio": 0.5,
            "rejected": False,
            "fused": True,
        }
        msg = state if model is m.StateMessage else status
        assert encode(msg) == m.generic_encode(msg)
        with pytest.raises(ValueError):
            encode({**msg, "tick": 3, "t_ns": math.nan})


def test_special_values() -> None:
    enc = m.encoder_for(m.SensorMessage.schema_name)
    base = {
        "t_ns": 2**64 + 3,
        "tick": -7,
        "role": "yaw_rate",
        "unit": "rad/s",
        "value": -0.0,
        "filtered": 1e16,
        "valid": True,
        "reason": 'not "ok" \\ \n é',
    }
    assert enc.encode(base) == m.generic_encode(base)
    assert b'"value":-0.0' in enc.encode(base)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError):
            enc.encode({**base, "value": bad})
    with pytest.raises(TypeError):
        enc.encode({**base, "value": object()})
    # a numpy float, an int for a float, a bool for an int: the generic bytes
    for variant in ({"value": np.float64(0.1)}, {"value": 3}, {"tick": True}):
        msg = {**base, **variant}
        assert enc.encode(msg) == m.generic_encode(msg)


def test_every_record_of_a_pipeline_run_encodes_as_before() -> None:
    from bench.pipeline_cost import _inputs, _pipeline

    cfg, params, ticks = _inputs(3.0)
    pipeline = _pipeline(cfg, params, ticks[0][1])
    encoders: dict[str, Any] = {}
    count = 0
    for tick, snapshot in ticks:
        for topic, _t, msg in pipeline.process(tick, snapshot):
            enc = encoders.get(topic) or encoders.setdefault(topic, encoder_for_topic(topic))
            assert enc.encode(msg) == m.generic_encode(msg), topic
            count += 1
    assert count > 300 * 15
    assert {t.split("/")[1] for t in encoders} >= {"raw", "sensor", "estimate", "baseline"}
