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
"""the schemas with a compiled encoder (the others use the generic one: lists of floats,
see daq.messages.encoder_for; /estimate/state's learning encoder is tested below)"""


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
    if hasattr(enc._encode, "learned"):  # a learning encoder: see the tests below
        return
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


# -- the learning encoder (/estimate/state) ------------------------------------------------

STATE_SPEC = m.model_fields_spec(m.StateMessage)


def _state(**over: Any) -> dict[str, Any]:
    msg: dict[str, Any] = {
        "t_ns": 10,
        "tick": 1,
        "x_m": 1.5,
        "y_m": -0.0,
        "theta_rad": 0.1,
        "speed_mps": 0.0,
        "yaw_rate_rps": 1e-300,
        "sensor_errors": {"gyro_bias_rps": 1e-3, "wheel%s": -2.5},
        "covariance_diagonal": {"x": 0.25, "y": 0.25, 'q"uote': 1e300},
        "distance_m": 12.0,
        "pose_covariance": [0.1, 0.0, -0.0, 0.0, 0.1, 0.2, -0.0, 0.2, 3.0],
        "at_rest": False,
    }
    msg.update(over)
    return msg


def test_the_state_encoder_learns_its_shape_and_stays_exact(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A state of the builders' shape is compiled once for its keys and lengths; the same
    shape again takes that template (the generic encoder is not reached), and the bytes
    are the generic ones, negative zeros and repeated floats included."""
    encode = m.learning_encoder(STATE_SPEC)
    first = _state()
    expected = m.generic_encode(first)
    assert encode(first) == expected and len(encode.learned) == 1
    calls: list[Any] = []
    generic = m.generic_encode
    monkeypatch.setattr(m, "generic_encode", lambda msg: calls.append(msg) or generic(msg))
    again = _state(tick=2, x_m=-0.0, y_m=1.5, sensor_errors={"gyro_bias_rps": 1e-3, "wheel%s": 0.0})
    assert encode(again) == generic(again) and calls == []
    # another shape (a new key, a list length): learned too, up to LEARNED_SHAPES
    other = _state(sensor_errors={"a": 1.0}, pose_covariance=[1.0])
    assert encode(other) == generic(other) and calls == [] and len(encode.learned) == 2
    # a value that fits no template goes to the generic encoder, errors included
    assert encode(_state(speed_mps=None)) == generic(_state(speed_mps=None))
    with pytest.raises(ValueError):
        encode(_state(x_m=math.inf))
    assert encode(first) == expected  # and back


def test_the_state_encoder_compiles_a_bounded_number_of_shapes() -> None:
    encode = m.learning_encoder(STATE_SPEC)
    for k in range(m.LEARNED_SHAPES + 3):
        msg = _state(pose_covariance=[0.5] * k)
        assert encode(msg) == m.generic_encode(msg)
    assert len(encode.learned) == m.LEARNED_SHAPES


def test_the_float_memo_is_exact_across_a_stream_and_its_clearing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(m, "FLOAT_MEMO_SIZE", 8)  # compiled below: clears every few states
    encode = m.learning_encoder(STATE_SPEC)
    values = [0.0, -0.0, 1.0, -1.0, 0.1, 1e-310, 5e-324, 2.0**53, 1.7976931348623157e308]
    for k in range(60):
        a, b, c = values[k % 9], values[(k * 5) % 9], values[(k * 7 + 1) % 9]
        msg = _state(
            tick=k,
            x_m=a,
            y_m=b,
            sensor_errors={"gyro_bias_rps": c, "wheel%s": a},
            pose_covariance=[a, b, c, c, b, a, 0.0, -0.0, float(k)],
        )
        assert encode(msg) == m.generic_encode(msg), msg
    assert len(encode.memo) <= 8 + 20  # cleared when over its size, before a state


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from([0.0, -0.0, 0.5, -0.5, 1e-300, 3.0]),
            st.one_of(FLOATS, st.none()),
            st.booleans(),
        ),
        min_size=1,
        max_size=12,
    )
)
def test_a_stream_of_states_encodes_as_the_generic_encoder(
    stream: list[tuple[float, float | None, bool]],
) -> None:
    """Stateful (the memo): every state of a stream, repeats and signed zeros among
    them, NaN and inf now and then, gives the generic encoder's outcome."""
    encode = m.learning_encoder(STATE_SPEC)
    for common, anything, rest in stream:
        msg = _state(
            x_m=common,
            y_m=anything,
            speed_mps=common,
            sensor_errors={"gyro_bias_rps": common, "wheel%s": common},
            pose_covariance=[common, anything, common],
            at_rest=rest,
        )
        assert _outcome(encode, msg) == _outcome(m.generic_encode, msg)
