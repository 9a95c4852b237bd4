"""Python's ``repr`` of many floats at once, through msgspec: the number texts of the hand-built JSON of
poses (service/session_pose.py, service/foxglove.py), byte for byte what ``%r`` gives.

``repr`` of a float costs about 0.3-0.6 us (CPython's shortest round-trip ``dtoa``); msgspec's JSON
encoder writes the same shortest round-trip digits about ten times faster, one call for many columns.
The two agree digit for digit for every finite float with ``1e-4 <= |v| < 1e16`` and for zeros (checked on
7.8 million random doubles and the edges, tests/test_json_floats.py); outside that range ``repr`` switches
to exponent notation with a signed two-digit exponent (``1e-05``, ``1e+16``) where msgspec writes
``0.00001`` or ``1e16``, and msgspec writes ``null`` for NaN and infinities, ``true``/``false`` for bools.
Each of those leaves a mark in msgspec's text that a number in range never has: a byte other than
digits, ``-``, ``.``, ``,`` and brackets (``e``, ``null``, ``true``, a string's quote) or ``0.0000`` (a value below
1e-4 in fixed notation). So :func:`repr_texts` encodes, looks for the marks over the whole text (one
``bytes.translate``, one substring search, the brackets counted: no nested lists), and answers None when it
finds one (or when msgspec refuses a value: ``numpy.float64``, objects), and the
caller falls back to ``repr`` for that call: the result is ``repr``'s in every case, only the cost differs
(a false alarm, such as ``10.00001``, costs the fallback, not a wrong byte). An ``int`` prints the same in
both (``repr(3) == "3"``). At import, a sample of values is printed both ways; should another msgspec
version print any of them otherwise, :data:`FAST` is False and :func:`repr_texts` always answers None.

Hand-written because no library gives ``repr``'s texts of many floats; msgspec (a dependency) does the
digit generation. docs/live-performance.md, "The sixth pass".
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import msgspec

__all__ = ["repr_texts", "FAST"]

log = logging.getLogger(__name__)

_encode = msgspec.json.Encoder().encode
_NUMBER_BYTES = b"0123456789-.,[]"
#: values checked at import against ``repr`` (shortest digits, ties, powers of ten, the range's edges)
_SAMPLES = [0.1, 0.2 + 0.1, 1 / 3, 2 / 3, 3.141592653589793, -2.718281828459045, 1e-4, 0.00012345678901234567,
            9999999999999998.0, 1e15, 123456789012345.6, 4503599627370496.5, 5e-4, 100.0, 1.0, -0.0, 0.0,
            0.30000000000000004, 1.7976931348623157e15, 2.5, 1e-3 * 7, 65.53600000000001, 12.345678901234567]


def repr_texts(columns: Sequence[Sequence[float]]) -> list[list[bytes]] | None:
    """``[[repr(v).encode() for v in col] for col in columns]``, or None when a value would not print as
    ``repr`` through msgspec (see the module docstring; the caller then uses ``repr``), or a column is empty."""
    return _texts(columns) if FAST else None


def _texts(columns: Sequence[Sequence[float]]) -> list[list[bytes]] | None:
    """:func:`repr_texts` through msgspec, whatever the import-time check said."""
    try:
        blob = _encode(columns)
    except (TypeError, ValueError, OverflowError, msgspec.EncodeError):
        return None
    # only numbers in fixed notation at or above 1e-4 (or zeros), in one non-empty list per column (no nesting)
    if (blob.translate(None, _NUMBER_BYTES) or b"0.0000" in blob or blob.count(b"[") != len(columns) + 1
            or b"[]" in blob):
        return None
    return [c.split(b",") for c in blob[2:-2].split(b"],[")]


def _same_as_repr() -> bool:
    """Whether the installed msgspec prints the samples as ``repr`` does (another version may not: then
    :func:`repr_texts` always answers None and callers use ``repr``)."""
    return _texts([_SAMPLES]) == [[repr(v).encode() for v in _SAMPLES]]


#: whether :func:`repr_texts` uses msgspec (checked at import against ``repr``)
FAST = _same_as_repr()
if not FAST:  # pragma: no cover - another msgspec version
    log.warning("msgspec %s prints floats unlike repr; pose JSON uses repr", msgspec.__version__)
