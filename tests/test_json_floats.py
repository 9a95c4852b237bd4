"""service/json_floats.py: ``repr_texts`` gives ``repr``'s text of every float (through msgspec) or None; it never
answers a text that differs from ``repr`` (docs/live-performance.md, "The sixth pass")."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.json_floats import repr_texts


def _edges() -> list[float]:
    out = [0.0, -0.0, 1.0, -1.0, 0.1, 0.2 + 0.1, 1e-4, -1e-4, 1e16, 2.5, 123456789012345.6, 9999999999999998.0,
           math.pi, -math.e, 1e15, 0.00012345678901234567]
    out += [math.nextafter(1e-4, 0.0), math.nextafter(1e-4, 1.0), math.nextafter(1e16, 0.0), math.nextafter(1e16, 2e16)]
    out += [1e-5, 1.5e-5, 9.9e-6, 5e-324, 1e-300, 1.7976931348623157e308, 1e22, -1e300]
    return out


def test_every_text_it_answers_is_repr_and_it_answers_for_values_in_range() -> None:
    rng = np.random.default_rng(17)
    bits = rng.integers(0, 2**63, 200_000, dtype=np.int64).view(np.float64)
    pool = np.concatenate([bits, -bits, rng.uniform(-100, 100, 50_000), rng.normal(0, 1e3, 50_000),
                           rng.uniform(-1, 1, 50_000) * 10.0 ** rng.integers(-6, 18, 50_000)])
    pool = pool[np.isfinite(pool)]
    inside = pool[((np.abs(pool) >= 1e-4) & (np.abs(pool) < 1e16)) | (pool == 0)].tolist()
    assert len(inside) > 100_000
    alarms = 0
    for k in range(0, len(inside), 997):  # columns of 997 values: one call each
        chunk = inside[k:k + 997]
        alarm = [v for v in chunk if "0.0000" in repr(v)]  # declined on purpose (10.00008...: see below)
        alarms += len(alarm)
        texts = repr_texts([chunk])
        if alarm:
            assert texts is None
            chunk = [v for v in chunk if v not in alarm]
            texts = repr_texts([chunk])
        assert texts is not None, chunk  # every other value in range has msgspec's text
        assert texts[0] == [repr(v).encode() for v in chunk]
    assert alarms < len(inside) // 1000


@pytest.mark.parametrize("v", _edges())
def test_an_edge_value_prints_as_repr_or_is_declined(v: float) -> None:
    texts = repr_texts([[1.5, v], [v]])
    inside = v == 0 or 1e-4 <= abs(v) < 1e16
    if inside:
        assert texts == [[b"1.5", repr(v).encode()], [repr(v).encode()]]
    else:
        assert texts is None  # exponent notation: repr writes 1e-05 / 1e+16, msgspec 0.00001 / 1e16


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, True, False, None, "1.0", b"1", [1.0], {"a": 1.0},
                                 np.float64(1.5), np.float32(0.5), np.int64(3), object()])
def test_what_does_not_print_as_repr_is_declined(bad: object) -> None:
    assert repr_texts([[1.0, bad, 2.0]]) is None


def test_ints_print_as_repr_and_columns_stay_apart() -> None:
    assert repr_texts([[3, -7, 2**70], [0.5], [10.5]]) == [[b"3", b"-7", str(2**70).encode()], [b"0.5"], [b"10.5"]]
    assert repr_texts(([1.25, 2.0], (3.5,))) == [[b"1.25", b"2.0"], [b"3.5"]]  # tuples as lists


def test_a_false_alarm_declines_rather_than_answering_wrong_and_empty_columns_are_declined() -> None:
    assert repr_texts([[10.00001]]) is None  # its text holds "0.0000": the caller uses repr (the same text)
    assert repr_texts([[]]) is None
    assert repr_texts([[1.0], []]) is None


def test_the_installed_msgspec_prints_as_repr_so_the_fast_path_is_on() -> None:
    from service import json_floats

    assert json_floats.FAST  # the import-time check against repr passed


@settings(max_examples=300, deadline=None)
@given(st.lists(st.lists(st.one_of(st.floats(), st.integers(-2**70, 2**70), st.booleans(), st.none()), min_size=1,
                         max_size=12), min_size=1, max_size=4))
def test_any_answer_is_repr_text_for_text(columns: list[list[object]]) -> None:
    texts = repr_texts(columns)
    if texts is not None:
        assert texts == [[repr(v).encode() for v in col] for col in columns]
    elif all(type(v) is float and (v == 0 or 1e-4 <= abs(v) < 1e16) and "0.0000" not in repr(v)
             for col in columns for v in col):
        raise AssertionError(f"declined floats in range: {columns}")
