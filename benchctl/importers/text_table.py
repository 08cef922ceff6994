"""Numeric text tables (CSV, semicolon, tab or whitespace separated) with errors that name the line and column.

numpy's C parser reads the body; a Python scan runs only to explain a failure.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchctl.errors import InputError


@dataclass
class TextTable:
    path: Path
    header: list[str] | None  # None: the file has no header line
    data: np.ndarray  # (N, M) float64
    first_data_line: int  # 1-based line number of data row 0

    def column(self, name: str) -> int:
        return self.header.index(name)

    def line_of_row(self, row: int) -> int:
        """File line of data row ``row`` (blank lines are skipped by the reader; error messages only)."""
        with open(self.path, encoding="utf-8", errors="replace") as fh:
            seen = -1
            for lineno, line in enumerate(fh, start=1):
                if lineno >= self.first_data_line and line.strip():
                    seen += 1
                    if seen == row:
                        return lineno
        return self.first_data_line + row


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _split(line: str, delimiter: str | None) -> list[str]:
    return [f.strip() for f in (line.split(delimiter) if delimiter else line.split())]


def sniff_delimiter(line: str) -> str | None:
    """',' ';' or tab when the line has one (in that order of preference), else None (whitespace)."""
    for d in (",", ";", "\t"):
        if d in line:
            return d
    return None


def read_table(path: str | Path, *, delimiter: str | None = "auto", what: str = "the samples") -> TextTable:
    """Read a numeric table; a first line that is not all numbers is its header."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file; expected {what}")
    with open(path, encoding="utf-8", errors="replace") as fh:
        first, first_lineno = "", 0
        for first_lineno, first in enumerate(fh, start=1):
            if first.strip():
                break
    if not first.strip():
        raise InputError(f"{path}: empty file; expected {what}")
    if delimiter == "auto":
        delimiter = sniff_delimiter(first)
    fields = _split(first.rstrip("\r\n"), delimiter)
    header = None if all(_is_number(f) for f in fields) else fields
    skip = first_lineno if header is not None else first_lineno - 1
    ncol = len(fields)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # header-only file
            data = np.loadtxt(path, delimiter=delimiter, skiprows=skip, ndmin=2, comments=None, dtype=np.float64)
        if data.size and data.shape[1] != ncol:
            raise ValueError("column count")
    except ValueError:
        _explain(path, skip, delimiter, ncol, header)
        raise InputError(f"{path}: could not be read as a numeric table") from None
    if data.size == 0:
        data = np.empty((0, ncol))
    table = TextTable(path=path, header=header, data=data, first_data_line=skip + 1)
    bad = ~np.isfinite(data)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise InputError(f"{path}:{table.line_of_row(int(row))}, column {col + 1}{_name(header, col)}: expected a "
                         f"finite number, got {float(data[row, col])!r}")
    return table


def _name(header, col) -> str:
    return f" ({header[col]})" if header and col < len(header) else ""


def _explain(path: Path, skip: int, delimiter: str | None, ncol: int, header) -> None:
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            if lineno <= skip or not line.strip():
                continue
            fields = _split(line.rstrip("\r\n"), delimiter)
            if len(fields) != ncol:
                shown = f" (as in the header: {', '.join(header)})" if header else " (as in the first line)"
                raise InputError(f"{path}:{lineno}: expected {ncol} values{shown}, got {len(fields)}")
            for j, f in enumerate(fields):
                if not _is_number(f):
                    raise InputError(f"{path}:{lineno}, column {j + 1}{_name(header, j)}: expected a number, "
                                     f"got {f!r}")


def required_columns(table: TextTable, names: tuple[str, ...], source: str) -> list[int]:
    """Indices of ``names`` in the header, or an InputError naming the first one missing."""
    if table.header is None:
        raise InputError(f"{table.path}:1: no header line; expected {source}'s columns {', '.join(names)}")
    for name in names:
        if name not in table.header:
            raise InputError(f"{table.path}:1: missing column {name!r}; expected {source}'s columns "
                             f"{', '.join(names)} (got {', '.join(table.header)})")
    return [table.header.index(n) for n in names]
