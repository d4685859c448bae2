"""Property-based fuzzing of the layout parsers (docs/architecture.md "Data"): for any text or
bytes, a parsed value or the project's own error, never another exception."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.data.images import decode_jpeg, inspect_jpeg
from bench.data.labels import parse_labels, read_labels
from bench.data.layout import LUX_BY_CODE, OBJECTS, parse_condition_name

FUZZ = settings(max_examples=300, deadline=None)
LINE_BREAK = re.compile(r"\r\n|\r|\n")

# Pieces of label files, odd and ordinary, glued together at random.
NUMBERS = st.sampled_from(
    ["0", "1", "-0.5", "1e-3", "1e999", "-1e999", "nan", "NaN", "-inf", "Infinity", "+inf",
     "1_000", "\u0661\u0662", "\uff11", "0x10", "1.5.2", "", " ", "9" * 5000, "\x00", "1\x00",
     "\ufeff1", "1e", ".", "-", "3.4028235e38"]
)  # fmt: skip
BREAKS = st.sampled_from(["\n", "\r\n", "\r", "\n\r", "\x0b", "\x0c", "\x1c", "\x85", "\u2028"])
PIECES = st.one_of(
    NUMBERS, BREAKS, st.sampled_from([",", ", ", ",,", "\ufeff", "\t", "\x00"]), st.text(max_size=8)
)
LABEL_TEXT = st.one_of(st.text(), st.lists(PIECES, max_size=40).map("".join))


def check_labels(labels, text_lines: int, path: str = "x/test.txt") -> None:
    assert all(math.isfinite(f) for f in labels.forces.values())
    assert all(0 <= frame <= 999_999_999 for frame in labels.lines)
    assert set(labels.forces) <= set(labels.lines) and not set(labels.forces) & labels.rejected
    lines = [p.line for p in labels.problems]
    assert len(lines) == len(set(lines))  # one problem a line at most
    for problem in labels.problems:
        assert problem.path == path and isinstance(problem.message, str)
        assert problem.line is not None and 1 <= problem.line <= text_lines


@pytest.mark.slow  # over 5 s (docs/testing.md)
@FUZZ
@given(LABEL_TEXT)
def test_parse_labels_never_raises(text):
    labels = parse_labels(text, "x/test.txt")
    check_labels(labels, len(LINE_BREAK.split(text.removeprefix("\ufeff"))))


@FUZZ
@given(
    st.one_of(
        st.binary(),
        st.tuples(LABEL_TEXT, st.binary(max_size=4), LABEL_TEXT).map(
            lambda t: (
                t[0].encode("utf-8", "surrogatepass") + t[1] + t[2].encode("utf-8", "surrogatepass")
            )
        ),
    )
)
def test_read_labels_never_raises_on_any_bytes(data):
    labels = read_labels(data, "x/test.txt")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        assert labels.undecodable and len(labels.problems) == 1 and labels.forces == {}
        assert labels.problems[0].message.startswith("not UTF-8 text")
        return
    check_labels(labels, len(LINE_BREAK.split(text.removeprefix("\ufeff"))))


@FUZZ
@given(
    st.dictionaries(
        st.integers(0, 999_999_999),
        st.floats(allow_nan=False, allow_infinity=False),
        max_size=12,
    ),
    st.sampled_from(["\n", "\r\n", "\r"]),
    st.booleans(),
    st.sampled_from(["", " ", "  \t"]),
)
def test_valid_label_files_parse_exactly(forces, newline, bom, pad):
    text = ("\ufeff" if bom else "") + "".join(
        f"{pad}{frame}{pad},{pad}{force!r}{pad},0{newline}" for frame, force in forces.items()
    )
    labels = parse_labels(text, "x/test.txt")
    assert labels.problems == [] and labels.forces == forces
    assert list(labels.lines.values()) == list(range(1, len(forces) + 1))


OBJECT_SPELLINGS = st.sampled_from(
    ["papercup", "paper cup", "Paper_Cup", "SPONGE", "tube", "stapler", "rock", "", " tube"]
)
SEPARATORS = st.sampled_from(["_", "__", "-", " ", "\x00", "\n", "\ufeff", "\udcff"])
DIGITS = st.one_of(
    st.integers(0, 120).map(str),
    st.sampled_from(["9" * 5000, "0" * 5000 + "10", "\u0661", "50", "70", "75", "100", "1e3"]),
)
UNDERSCORE_MOSTLY = st.one_of(st.just("_"), SEPARATORS)
NAMES = st.one_of(
    st.text(),
    st.tuples(
        OBJECT_SPELLINGS, UNDERSCORE_MOSTLY, DIGITS, UNDERSCORE_MOSTLY, DIGITS, st.text(max_size=2)
    ).map("".join),
    st.lists(st.one_of(OBJECT_SPELLINGS, SEPARATORS, DIGITS, st.text(max_size=6)), max_size=8).map(
        "".join
    ),
)


@FUZZ
@given(NAMES)
def test_parse_condition_name_gives_a_condition_or_names_the_folder(name):
    try:
        obj, angle, lux = parse_condition_name(name)
    except ValueError as err:
        assert type(err) is ValueError and str(err).startswith(f"folder {name!r}")
        return
    assert obj in OBJECTS and 0 <= angle <= 90 and lux in LUX_BY_CODE.values()


@FUZZ
@given(
    st.sampled_from(["papercup", "paper cup", "Paper_Cup", "PAPER-CUP", "sponge", "Tube"]),
    st.integers(0, 90),
    st.sampled_from(sorted(LUX_BY_CODE)),
    st.integers(0, 3),
)
def test_valid_condition_names_parse_exactly(obj, angle, code, zeros):
    name = f"{obj}_{'0' * zeros}{angle}_{code}"
    expected_object = re.sub(r"[\s_\-]+", "", obj).lower()
    assert parse_condition_name(name) == (expected_object, angle, LUX_BY_CODE[code])


@FUZZ
@given(st.binary(max_size=600))
def test_jpeg_inspection_and_decoding_never_raise(tail):
    data = b"\xff\xd8\xff" + tail
    header = inspect_jpeg(data)
    assert header.truncated is None or isinstance(header.truncated, str)
    image, why, _ = decode_jpeg(data)
    assert (image is None) != (why is None)
    if image is not None:
        assert isinstance(image, np.ndarray) and header.truncated is None
