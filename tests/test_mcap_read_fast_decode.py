""":class:`~services.audit.mcap_read.FlatLayout` against ``json.loads``: whenever the
layout decoder gives values they are exactly ``json.loads``' (same keys in order, same
types, floats bit for bit), on posd's own raw-sample payloads (which it must take), on
other encodings of them (spaces, escapes, non-ASCII, NaN) and on mutated bytes."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from daq import messages
from services.audit.mcap_read import FLOAT_MEMO_SIZE, FlatLayout, raw_sample_layouts

LAYOUTS = raw_sample_layouts()
COUNTER = LAYOUTS["posd.RawCounter"]
CODE = LAYOUTS["posd.RawCode"]


def exact(value: Any) -> Any:
    """A value with its types spelled out (True is not 1, -0.0 is not 0.0, NaN is NaN)."""
    if isinstance(value, dict):
        return ("dict", [(k, exact(v)) for k, v in value.items()])
    if isinstance(value, list):
        return ("list", [exact(v) for v in value])
    if isinstance(value, float):
        return ("float", value.hex() if math.isfinite(value) else repr(value))
    return (type(value).__name__, repr(value))


def outcome(fn: Any, payload: bytes) -> Any:
    try:
        return ("value", exact(fn(payload)))
    except Exception as exc:
        return (type(exc).__name__, str(exc))


def check(layout: FlatLayout, payload: bytes) -> bool:
    """The property; True if the layout took the payload."""
    values = layout.values(payload)
    assert outcome(layout.decode, payload) == outcome(json.loads, payload)
    if values is None:
        return False
    reference = json.loads(payload)
    assert tuple(reference) == layout.keys
    assert exact(list(values)) == exact(list(reference.values()))
    return True


posd_text = st.text(
    st.characters(min_codepoint=0x20, max_codepoint=0x7E, exclude_characters='"\\'),
    max_size=12,
)
"""what posd's channel names, roles, reasons and details are: printable ASCII, nothing
JSON escapes (a string with an escape goes to the scanner, as the other tests check)"""
any_text = st.text(max_size=8)
floats = st.floats(allow_nan=False, allow_infinity=False) | st.sampled_from(
    [0.0, -0.0, 5e-324, 1.7976931348623157e308, 1e16, 1e-7, 0.1]
)
ints = st.integers(-(2**63), 2**64) | st.integers() | st.sampled_from([0, -1, 10**30])
optional_int = st.none() | ints
optional_float = st.none() | floats


def counter_message(draw: Any, text: Any) -> dict[str, Any]:
    return {
        "t_ns": draw(ints),
        "tick": draw(ints),
        "channel": draw(text),
        "role": draw(text),
        "raw": draw(optional_int),
        "count": draw(optional_int),
        "travel_m": draw(optional_float),
        "valid": draw(st.booleans()),
        "reason": draw(text),
        "detail": draw(text),
    }


def code_message(draw: Any, text: Any) -> dict[str, Any]:
    return {
        "t_ns": draw(ints),
        "tick": draw(ints),
        "channel": draw(text),
        "role": draw(text),
        "raw": draw(optional_int),
        "value": draw(optional_float),
        "age_ns": draw(ints),
        "valid": draw(st.booleans()),
        "reason": draw(text),
        "detail": draw(text),
    }


@st.composite
def posd_payloads(draw: Any) -> tuple[FlatLayout, bytes]:
    """A raw sample as posd's own encoder writes it."""
    kind = draw(st.sampled_from(["posd.RawCounter", "posd.RawCode"]))
    build = counter_message if kind == "posd.RawCounter" else code_message
    message = build(draw, posd_text)
    return LAYOUTS[kind], messages.encoder_for(kind).encode(message)


SCALARS = (
    st.none()
    | st.booleans()
    | ints
    | st.floats(allow_nan=True, allow_infinity=True)
    | any_text
    | st.lists(st.integers(), max_size=2)
    | st.dictionaries(st.text(max_size=2), st.integers(), max_size=1)
)


@st.composite
def other_payloads(draw: Any) -> tuple[FlatLayout, bytes]:
    """Near misses: any scalar in a field, keys dropped, added or reordered, other JSON
    spellings (spaces, escapes, non-ASCII, NaN), then bytes mutated."""
    kind = draw(st.sampled_from(["posd.RawCounter", "posd.RawCode"]))
    build = counter_message if kind == "posd.RawCounter" else code_message
    message = build(draw, any_text)
    for key in draw(st.lists(st.sampled_from(list(message)), max_size=3)):
        message[key] = draw(SCALARS)
    items = list(message.items())
    if draw(st.booleans()):
        items = draw(st.permutations(items))
    if draw(st.booleans()):
        items = items[: draw(st.integers(0, len(items)))]
    if draw(st.booleans()):
        items.append((draw(st.text(max_size=6)), draw(SCALARS)))
    text = json.dumps(
        dict(items),
        separators=draw(st.sampled_from([(",", ":"), (", ", ": "), (",", ": ")])),
        ensure_ascii=draw(st.booleans()),
    )
    data = bytearray(text.encode("utf-8", "surrogatepass"))
    for _ in range(draw(st.integers(0, 3))):
        if not data:
            break
        at = draw(st.integers(0, len(data) - 1))
        action = draw(st.sampled_from(["replace", "insert", "delete"]))
        byte = draw(st.sampled_from(b' ,:."\\-+eE0159tfnul{}[]\x00\x1f\x7f\x80\xff'))
        if action == "replace":
            data[at] = byte
        elif action == "insert":
            data.insert(at, byte)
        else:
            del data[at]
    return LAYOUTS[kind], bytes(data)


@st.composite
def mutated_posd_payloads(draw: Any) -> tuple[FlatLayout, bytes]:
    """posd's own payloads with a byte or two changed: numbers respelled (a digit to
    '.', 'e', '-', ...), a quote or brace lost, a space or an escape let in."""
    layout, payload = draw(posd_payloads())
    data = bytearray(payload)
    for _ in range(draw(st.integers(1, 2))):
        at = draw(st.integers(0, len(data) - 1))
        byte = draw(st.sampled_from(b' ,:."\\-+eE0123456789tfnul{}\x7f'))
        if draw(st.booleans()):
            data[at] = byte
        else:
            data.insert(at, byte)
    return layout, bytes(data)


@settings(max_examples=400, deadline=None)
@given(posd_payloads())
def test_posd_raw_samples_take_the_layout_and_decode_exactly(
    case: tuple[FlatLayout, bytes],
) -> None:
    layout, payload = case
    assert check(layout, payload), payload


@settings(max_examples=800, deadline=None)
@given(other_payloads())
def test_every_other_payload_decodes_as_json_loads(case: tuple[FlatLayout, bytes]) -> None:
    check(*case)


TEMPLATE = (
    b'{"t_ns":%s,"tick":0,"channel":"gyro_z","role":"yaw_rate","raw":%s,"value":%s,'
    b'"age_ns":0,"valid":%s,"reason":%s,"detail":%s}'
)


@pytest.mark.parametrize(
    ("fields", "taken"),
    [
        ((b"5", b"512", b"0.25", b"true", b'"ok"', b'""'), True),
        ((b"-0", b"null", b"-0.0", b"false", b'"stuck"', b'"x y"'), True),
        ((b"5", b"512", b"1e-05", b"true", b'"ok"', b'""'), True),
        ((b"5", b"512", b"2.5E+300", b"true", b'"ok"', b'""'), True),
        ((b"5", b"512", b"1e999", b"true", b'"ok"', b'""'), True),  # inf, as json.loads
        ((b"9" * 40, b"512", b"0.5", b"true", b'"ok"', b'""'), True),  # a huge int
        ((b"9" * 5000, b"512", b"0.5", b"true", b'"ok"', b'""'), False),  # > int() limit
        ((b"5", b"512", b"1", b"true", b'"ok"', b'""'), False),  # an int in a float field
        ((b"5", b"512", b"NaN", b"true", b'"ok"', b'""'), False),
        ((b"5", b"512", b"-Infinity", b"true", b'"ok"', b'""'), False),
        ((b"05", b"512", b"0.5", b"true", b'"ok"', b'""'), False),  # not JSON
        ((b"5", b"512", b".5", b"true", b'"ok"', b'""'), False),  # not JSON
        ((b"5", b"512", b"1.", b"true", b'"ok"', b'""'), False),  # not JSON
        ((b"+5", b"512", b"0.5", b"true", b'"ok"', b'""'), False),  # not JSON
        ((b"5", b"512", b"0.5", b"1", b'"ok"', b'""'), False),  # not a bool
        ((b"5", b"512", b"0.5", b"true", b'"o\\u006b"', b'""'), False),  # an escape
        ((b"5", b"512", b"0.5", b"true", b'"ok"', b'"\\""'), False),
        ((b"5", b"512", b"0.5", b"true", b'"ok"', b'"\xc3\xa9"'), False),  # non-ASCII
        ((b"5", b"512", b"0.5", b"true", b'"ok"', b'"\t"'), False),  # a control character
        ((b"5", b"512", b"0.5", b"true", b"null", b'""'), False),  # str, not str?
        ((b"5 ", b"512", b"0.5", b"true", b'"ok"', b'""'), False),  # a space
        ((b"1_000", b"512", b"0.5", b"true", b'"ok"', b'""'), False),  # int() takes it
    ],
)
def test_spellings_at_the_edge_of_the_layout(fields: tuple[bytes, ...], taken: bool) -> None:
    payload = TEMPLATE % fields
    assert check(CODE, payload) is taken


def test_reordered_repeated_and_extra_keys_are_not_the_layout() -> None:
    base = messages.encoder_for("posd.RawCounter").encode(
        {
            "t_ns": 1,
            "tick": 2,
            "channel": "enc_rl",
            "role": "left_wheel",
            "raw": 3,
            "count": 4,
            "travel_m": 0.5,
            "valid": True,
            "reason": "ok",
            "detail": "",
        }
    )
    assert check(COUNTER, base)
    assert not check(CODE, base)
    swapped = base.replace(b'"t_ns":1,"tick":2', b'"tick":2,"t_ns":1')
    assert not check(COUNTER, swapped)
    repeated = base.replace(b'"tick":2', b'"tick":2,"tick":3')
    assert not check(COUNTER, repeated)
    assert not check(COUNTER, base[:-1] + b',"extra":1}')
    assert not check(COUNTER, b" " + base)
    assert not check(COUNTER, base + b"\n")
    assert not check(COUNTER, b"\xef\xbb\xbf" + base)  # a BOM: json.loads refuses it


@example(tokens=["0.1", "-0.1", "0.1"])
@given(st.lists(st.sampled_from(["0.1", "-0.0", "0.0", "1e-07", "123.456", "null"]), max_size=30))
def test_the_float_memo_is_exact(tokens: list[str]) -> None:
    for token in tokens:
        payload = TEMPLATE % (b"1", b"2", token.encode(), b"true", b'"ok"', b'""')
        assert check(CODE, payload)


def test_the_float_memo_is_bounded() -> None:
    layout = FlatLayout(messages.model_fields_spec(messages.RawCodeMessage))
    for k in range(FLOAT_MEMO_SIZE + 50):
        payload = TEMPLATE % (b"1", b"2", b"%d.5" % k, b"true", b'"ok"', b'""')
        values = layout.values(payload)
        assert values is not None and values[5] == k + 0.5
    scope = layout.values.__globals__
    assert len(scope["floats"]) == FLOAT_MEMO_SIZE


def test_layouts_refuse_what_they_cannot_decode() -> None:
    with pytest.raises(ValueError, match="not a scalar leaf"):
        FlatLayout(("obj", (("a", ("list", "float")),)))
    with pytest.raises(ValueError, match="distinct"):
        FlatLayout(("obj", (("a", "int"), ("a", "int"))))
    with pytest.raises(ValueError, match="flat layout"):
        FlatLayout(("list", "int"))
    weird = FlatLayout(("obj", (('q"uote', "str?"), ("b\\s", "float"), ("ü", "bool"))))
    compact = json.dumps({'q"uote': None, "b\\s": 1.5, "ü": False}, separators=(",", ":"))
    assert check(weird, compact.encode())
    assert check(weird, b'{"q\\"uote":"x","b\\\\s":2e3,"\\u00fc":true}')


@settings(max_examples=1000, deadline=None)
@given(mutated_posd_payloads())
def test_posd_payloads_with_a_byte_changed_decode_as_json_loads(
    case: tuple[FlatLayout, bytes],
) -> None:
    check(*case)
