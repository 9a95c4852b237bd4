"""Shared pieces of the dataset importers: strict text tables, exact stamps, atomic output.

Every parser here reads line by line and names the file, the 1-based line number and what was
expected when it rejects input (:class:`DatasetFormatError`). Output goes to a temporary file in
the destination folder that is renamed into place only once it is complete, so a failed import
leaves no partial log behind.
"""

from __future__ import annotations

import logging
import math
import os
import re
import tempfile
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.sequence import Sequence
from service.mcaplog import write_sequence
from service.messages import RunConfig

__all__ = [
    "DatasetFormatError",
    "TextTable",
    "ImportResult",
    "read_table",
    "stamp_ns",
    "atomic_output",
    "write_result",
    "epochs_from_rows",
    "require_nondecreasing",
    "zero_order_hold",
]

log = logging.getLogger(__name__)


class DatasetFormatError(ValueError):
    """A dataset file does not have the documented format.

    ``path``: the file; ``line``: 1-based line number (None for whole-file problems);
    ``expected``: what the importer expected there; ``got``: what it found (may be empty).
    """

    def __init__(self, path: str | Path, line: int | None, expected: str, got: str = "") -> None:
        self.path = Path(path)
        self.line = line
        self.expected = expected
        self.got = got
        where = f"{self.path}:{line}" if line is not None else f"{self.path}"
        text = f"{where}: expected {expected}"
        if got:
            text += f"; got {got}"
        super().__init__(text)


_DECIMAL = re.compile(r"^(\d+)(?:\.(\d*))?$")


def stamp_ns(text: str, path: str | Path, line: int) -> int:
    """Non-negative decimal seconds ``text`` as integer nanoseconds, exact for up to 9 decimals.

    ``1248272272.841`` -> ``1248272272841000000`` (a float64 product would be off by up to ~100 ns
    at epoch magnitudes). Exponent forms fall back to float arithmetic.
    """
    m = _DECIMAL.match(text)
    if m:
        frac = (m.group(2) or "")[:10].ljust(10, "0")
        ns = int(m.group(1)) * 1_000_000_000 + int(frac[:9])
        return ns + (1 if int(frac[9]) >= 5 else 0)
    try:
        v = float(text)
    except ValueError:
        raise DatasetFormatError(path, line, "a time in seconds (non-negative decimal number)", repr(text)) from None
    if not math.isfinite(v) or v < 0:
        raise DatasetFormatError(path, line, "a finite, non-negative time in seconds", repr(text))
    return int(round(v * 1e9))


@dataclass(frozen=True)
class TextTable:
    """Numeric columns of a whitespace-separated text file, with the line number of every row."""

    path: Path
    columns: tuple[str, ...]
    values: NDArray[np.float64]  # (n, c)
    line_numbers: NDArray[np.int64]  # (n,), 1-based
    stamps_ns: NDArray[np.int64] | None  # (n,) from column 0 when time_column is set
    comment_lines: int
    blank_lines: int
    crlf_lines: int

    def __len__(self) -> int:
        return int(self.values.shape[0])

    def col(self, name: str) -> NDArray[np.float64]:
        return self.values[:, self.columns.index(name)]


def read_table(
    path: str | Path,
    columns: tuple[str, ...],
    *,
    time_column: bool = True,
    comment: str = "#",
    min_columns: int | None = None,
) -> TextTable:
    """Read a whitespace-separated numeric table.

    ``columns`` names the expected columns (used in error messages). Lines starting with
    ``comment`` and blank lines are skipped and counted; CRLF and LF endings are both accepted
    (counted). With ``time_column`` the first column is a time in seconds, also returned exactly
    as nanoseconds. Rows must have exactly ``len(columns)`` fields (at least ``min_columns`` if
    given, extra fields ignored), every value finite. Raises :class:`DatasetFormatError`.
    """
    p = Path(path)
    want = len(columns)
    need = want if min_columns is None else min_columns
    expected_row = f"{want} whitespace-separated numbers ({' '.join(columns)})"
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise DatasetFormatError(p, None, f"a file with {expected_row} per line", "no such file") from None
    rows: list[list[float]] = []
    stamps: list[int] = []
    numbers: list[int] = []
    comments = blanks = crlf = 0
    lines = raw.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    for i, bline in enumerate(lines, start=1):
        if bline.endswith(b"\r"):
            crlf += 1
            bline = bline[:-1]
        try:
            text = bline.decode("ascii")
        except UnicodeDecodeError:
            raise DatasetFormatError(p, i, "ASCII text", "non-ASCII bytes") from None
        s = text.strip()
        if not s:
            blanks += 1
            continue
        if s.startswith(comment):
            comments += 1
            continue
        fields = s.split()
        if len(fields) < need or (min_columns is None and len(fields) != want):
            raise DatasetFormatError(p, i, expected_row, f"{len(fields)} fields: {s[:80]!r}")
        fields = fields[:want]
        try:
            vals = [float(f) for f in fields]
        except ValueError:
            raise DatasetFormatError(p, i, expected_row, repr(s[:80])) from None
        if not all(math.isfinite(v) for v in vals):
            raise DatasetFormatError(p, i, f"finite numbers ({' '.join(columns)})", repr(s[:80]))
        if time_column:
            stamps.append(stamp_ns(fields[0], p, i))
        rows.append(vals)
        numbers.append(i)
    if not rows:
        raise DatasetFormatError(p, None, f"at least one data row of {expected_row}", "no data rows")
    return TextTable(
        path=p,
        columns=columns,
        values=np.array(rows, dtype=np.float64).reshape(-1, want),
        line_numbers=np.array(numbers, dtype=np.int64),
        stamps_ns=np.array(stamps, dtype=np.int64) if time_column else None,
        comment_lines=comments,
        blank_lines=blanks,
        crlf_lines=crlf,
    )


def require_nondecreasing(table: TextTable, what: str = "time") -> None:
    """Raise at the first row whose stamp is earlier than the previous row's."""
    assert table.stamps_ns is not None
    back = np.flatnonzero(np.diff(table.stamps_ns) < 0)
    if back.size:
        r = int(back[0]) + 1
        raise DatasetFormatError(
            table.path,
            int(table.line_numbers[r]),
            f"non-decreasing {what} (previous row, line {int(table.line_numbers[r - 1])}, "
            f"has {table.stamps_ns[r - 1] * 1e-9:.3f} s)",
            f"{table.stamps_ns[r] * 1e-9:.3f} s",
        )


def epochs_from_rows(stamps_ns: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Group sorted row stamps into epochs: ``(epoch_stamps (E,), offsets (E + 1,))`` in CSR form."""
    if stamps_ns.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(1, dtype=np.int64)
    starts = np.concatenate(([0], np.flatnonzero(np.diff(stamps_ns)) + 1))
    offsets = np.concatenate((starts, [stamps_ns.size])).astype(np.int64)
    return stamps_ns[starts].astype(np.int64), offsets


@dataclass
class ImportResult:
    """What an importer produced: the log's config and arrays, and an account of the input.

    ``read``: counts of what was read (rows per file, controls, epochs, ...); ``skipped``: rows or
    items left out, by reason; ``notes``: one-line facts worth printing (frames, defaults used).
    """

    config: RunConfig
    sequence: Sequence
    read: dict[str, int] = field(default_factory=dict)
    skipped: Counter[str] = field(default_factory=Counter)
    notes: list[str] = field(default_factory=list)
    details: dict[str, Any] = field(default_factory=dict)

    def summary_lines(self) -> list[str]:
        seq = self.sequence
        out = [
            f"source       {self.config.source}",
            f"motion model {self.config.motion_model.name}  control noise {[round(v, 6) for v in self.config.control_noise]}",
            f"sensor       sigma_range {self.config.sensor.sigma_range_m:.4g} m, sigma_bearing "
            f"{self.config.sensor.sigma_bearing_rad:.4g} rad, max range {self.config.sensor.max_range_m:.4g} m, "
            f"fov {self.config.sensor.fov_rad:.4g} rad, ids: {self.config.observations_have_ids}",
            f"controls     {seq.n_controls}",
            f"epochs       {seq.n_epochs}",
            f"observations {seq.n_observations}",
            f"truth poses  {0 if seq.truth_stamps_ns is None else seq.truth_stamps_ns.shape[0]}",
            f"true map     {0 if seq.true_landmarks is None else seq.true_landmarks.shape[0]} landmarks",
            f"duration     {seq.duration_s():.3f} s",
        ]
        out += [f"read         {k}: {v}" for k, v in self.read.items()]
        if self.skipped:
            out += [f"skipped      {k}: {v}" for k, v in sorted(self.skipped.items())]
        else:
            out.append("skipped      nothing")
        out += [f"note         {n}" for n in self.notes]
        return out


@contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it to ``path`` only if the block succeeds."""
    dest = Path(path)
    folder = dest.parent if str(dest.parent) else Path(".")
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: output folder does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".part", dir=folder)
    os.close(fd)
    tmp_path = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    try:
        os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp makes it 0600; give it a normal file's mode
        yield tmp_path
        os.replace(tmp_path, dest)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def write_result(result: ImportResult, path: str | Path) -> None:
    """Write the imported run as an MCAP log at ``path`` (atomically: complete or absent)."""
    with atomic_output(path) as tmp:
        write_sequence(tmp, result.config, result.sequence)
    log.info("wrote %s (%d controls, %d epochs)", path, result.sequence.n_controls, result.sequence.n_epochs)


def zero_order_hold(
    stamps_ns: NDArray[np.int64], values: NDArray[np.float64]
) -> tuple[NDArray[np.int64], NDArray[np.float64], int, int]:
    """Controls from "row i holds from t_i until t_{i+1}" data (docs/design.md, control semantics).

    Row i's values become the control at stamp ``t_{i+1}`` (acting over ``(t_i, t_{i+1}]``), so the
    run starts at ``t_0``. Returns ``(stamps, controls, zero_hold_rows, last_rows)``: rows whose next
    stamp equals their own (they act for no time) are left out and counted, and so is the last row
    (nothing follows it).
    """
    if stamps_ns.shape[0] < 2:
        return np.zeros(0, dtype=np.int64), values[:0], 0, int(stamps_ns.shape[0])
    nxt = stamps_ns[1:]
    hold = nxt > stamps_ns[:-1]
    return nxt[hold].astype(np.int64), values[:-1][hold], int(np.count_nonzero(~hold)), 1
