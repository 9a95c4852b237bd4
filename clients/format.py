"""Human output of the ``sofastslam`` commands: numbers, units and tables (docs/cli.md).

One rule for every command, so the same quantity reads the same everywhere:

- lengths, positions and position errors in metres (``m``); headings, heading errors and their
  standard deviations in degrees (``deg``), converted here from the radians of the data;
  durations and stamps in seconds (``s``; stamps to the millisecond); consistency statistics
  (NEES, NIS) and N_eff without unit (``[-]`` in a header), to 3 significant figures;
- 4 significant figures by default (:func:`num`), coordinates at most to the millimetre,
  degrees at most to the hundredth; ``-`` for a missing value;
- every table header names its unit in brackets: ``pos RMSE [m]``.

Progress of long commands (:class:`ProgressLines`): a rewritten line on a terminal, whole lines
(no ``\r``) in a pipe or a log file.

Standard library only, so the thin REST commands start at once.
"""

from __future__ import annotations

import math
import shutil
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from typing import TextIO

__all__ = [
    "MISSING",
    "num",
    "metres",
    "degrees",
    "seconds",
    "stamp_s",
    "table",
    "fields",
    "counts",
    "sigma",
    "plural",
    "ProgressLines",
]

MISSING = "-"


def num(value: float | int | None, sig: int = 4, *, max_decimals: int | None = None, trim: bool = False) -> str:
    """``value`` to ``sig`` significant figures in positional notation (``3.185``, ``0.01234``,
    ``2089``; whole numbers keep all their digits: ``123457``), at most ``max_decimals`` decimals; scientific only below 1e-4.

    Integers print as they are; ``None`` as ``-``; NaN and infinities as ``nan``/``inf``/``-inf``.
    ``trim`` drops trailing zeros (for settings, which are exact: ``0.3`` rather than ``0.3000``).
    """
    if value is None:
        return MISSING
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if sig < 1:
        raise ValueError(f"sig must be >= 1, got {sig}")
    x = float(value)
    if not math.isfinite(x):
        return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if x == 0.0:
        return "0"
    rounded = float(f"{x:.{sig - 1}e}")  # to sig figures first, so 9.9996 counts as 10.00
    magnitude = math.floor(math.log10(abs(rounded)))
    if magnitude < -4 and (max_decimals is None or max_decimals > -magnitude):
        return f"{x:.{sig - 1}e}"
    decimals = max(sig - 1 - magnitude, 0)
    if max_decimals is not None:
        decimals = min(decimals, max_decimals)
    text = f"{x:.{decimals}f}"
    if trim and "." in text:
        text = text.rstrip("0").rstrip(".")
    return "0" if float(text) == 0.0 else text  # zero at the allowed resolution prints as 0, never -0.000


def metres(value: float | None, sig: int = 4, *, trim: bool = False) -> str:
    """A position or length in metres, at most to the millimetre (no unit appended)."""
    return num(value, sig, max_decimals=3, trim=trim)


def degrees(radians: float | None, sig: int = 4, *, trim: bool = False) -> str:
    """An angle given in radians, printed in degrees, at most to the hundredth (no unit appended)."""
    return MISSING if radians is None else num(math.degrees(radians), sig, max_decimals=2, trim=trim)


def seconds(value: float | None, sig: int = 4) -> str:
    """A duration in seconds (no unit appended)."""
    return num(value, sig)


def plural(n: int, word: str) -> str:
    """``1 landmark``, ``2 landmarks``."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def stamp_s(stamp_ns: int | None) -> str:
    """A stamp given in nanoseconds, printed in seconds to the millisecond (no unit appended)."""
    return MISSING if stamp_ns is None else f"{stamp_ns / 1e9:.3f}"


def sigma(variance: float | None) -> float | None:
    """The standard deviation of a variance (negative round-off clamps to 0; None stays None)."""
    return None if variance is None else math.sqrt(max(float(variance), 0.0))


def _is_numeric(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return cell in (MISSING, "n/a")
    return True


def table(headers: Sequence[str], rows: Iterable[Sequence[object]], *, indent: str = "") -> list[str]:
    """Lines of a plain-text table: columns as wide as their widest cell, numbers right-aligned,
    text left-aligned, two spaces between columns. Cells are printed with ``str``."""
    cells = [[str(c) for c in row] for row in rows]
    for i, row in enumerate(cells):
        if len(row) != len(headers):
            raise ValueError(f"table row {i} has {len(row)} cells; expected {len(headers)} (one per header)")
    widths = [max([len(h)] + [len(r[j]) for r in cells]) for j, h in enumerate(headers)]
    numeric = [bool(cells) and all(_is_numeric(r[j]) for r in cells) for j in range(len(headers))]

    def line(row: Sequence[str]) -> str:
        parts = [c.rjust(w) if n else c.ljust(w) for c, w, n in zip(row, widths, numeric)]
        return (indent + "  ".join(parts)).rstrip()

    return [line(list(headers))] + [line(r) for r in cells]


def fields(pairs: Iterable[tuple[str, object]], *, indent: str = "") -> list[str]:
    """Lines ``label   value`` with the values aligned after the longest label."""
    items = [(label, str(value)) for label, value in pairs]
    width = max((len(label) for label, _ in items), default=0)
    return [f"{indent}{label:<{width}}  {value}".rstrip() for label, value in items]


def counts(d: Mapping[str, int]) -> str:
    """``reason n, reason n`` sorted by reason, or ``none``."""
    return ", ".join(f"{k} {v}" for k, v in sorted(d.items())) or "none"


class ProgressLines:
    """Progress of a long command on ``stream`` (default stderr): one rewritten line on a terminal;
    otherwise (a pipe, a log file) whole lines, one per 10 % step or new stage, never ``\\r``."""

    def __init__(self, stream: TextIO | None = None, *, tty: bool | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.t0 = time.perf_counter()
        self._decile = -1
        self._stage = ""
        self._open = False  # a rewritten line is on the terminal

    def __call__(self, fraction: float, message: str, stage: str = "") -> None:
        pct = 100.0 * min(max(fraction, 0.0), 1.0)
        elapsed = time.perf_counter() - self.t0
        text = f"[{pct:5.1f} %] {elapsed:6.1f} s  {message}"
        if self.tty:
            width = max(shutil.get_terminal_size((100, 24)).columns - 1, 20)
            self.stream.write("\r" + text[:width].ljust(width))
            self._open = True
            if fraction >= 1.0:
                self.end()
        elif int(pct // 10) > self._decile or stage != self._stage:
            self._decile, self._stage = int(pct // 10), stage
            self.stream.write(text + "\n")
        self.stream.flush()

    def end(self) -> None:
        """Finish a rewritten terminal line (so what follows starts on a new line)."""
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False
