"""The rows of a point table: feature names, cells, and the parse of the data rows into
labels, features, coordinates and times (column by column where every row allows it, else
row by row, naming the line of the first bad one). Used by :mod:`metrology.importers`."""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Sequence

import numpy as np

from cam.errors import InputFileError
from cam.heap import collector_paused

__all__ = [
    "FEATURE_REFERENCE",
    "FEATURE_SURFACE",
    "check_feature",
    "is_number",
    "number",
    "parse_columns",
    "parse_rows",
    "split_row",
]

FEATURE_SURFACE = "surface"
FEATURE_REFERENCE = "reference"
_DATUM_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


def check_feature(feature: str, datums: Sequence[str] | None = None) -> str | None:
    """Why ``feature`` is not a known feature name, or None when it is.

    Known: ``surface``, ``reference`` and ``datum_<name>``; with ``datums`` (the part's
    datum plane names) only those names.
    """
    if feature in (FEATURE_SURFACE, FEATURE_REFERENCE):
        return None
    if feature.startswith("datum_"):
        name = feature.removeprefix("datum_")
        if datums is not None:
            if name in datums:
                return None
            known = ", ".join(f"datum_{d}" for d in datums)
            return f"unknown datum {feature!r} (the part's datum planes: {known})"
        if _DATUM_NAME.match(name):
            return None
    known = "surface, reference, " + (
        ", ".join(f"datum_{d}" for d in datums) if datums is not None else "datum_<name>"
    )
    return f"unknown feature {feature!r} (known: {known})"


def split_row(line: str, delimiter: str | None) -> list[str]:
    """The cells of one table row (``delimiter`` None: whitespace, quotes stripped)."""
    if delimiter is None:
        return [c.strip().strip('"') for c in line.split()]
    return [c.strip() for c in next(csv.reader([line], delimiter=delimiter))]


def number(cell: str, decimal: str) -> float:
    """A table cell as a number (``decimal`` "," reads a decimal comma)."""
    return float(cell.replace(",", ".") if decimal == "," else cell)


def parse_columns(rows, delim, header, cols, decimal, datums):
    """What :func:`parse_rows` returns, column by column (a 1e6-row file in seconds, not a
    minute), or None when any row needs the row loop: quotes, a wrong count, a bad or
    non-finite number, an empty or repeated label, an unknown feature."""
    if any('"' in s for _, s in rows):
        return None
    split = [s.split(delim) for _, s in rows]
    if any(len(c) != len(header) for c in split):
        return None
    columns = list(zip(*split, strict=True)) if split else [()] * len(header)

    def numbers(col, empty_nan=False):
        # numpy's str -> float cast parses as float() does (whitespace, "1_0", "inf").
        cells = np.array(col, dtype=str)
        if decimal == ",":
            cells = np.char.replace(cells, ",", ".")
        if empty_nan:
            cells = np.char.strip(cells)
            cells[cells == ""] = "nan"
        return cells.astype(float)

    try:
        xyz = np.column_stack([numbers(columns[cols[k]]) for k in "xyz"]).reshape(-1, 3)
        t = numbers(columns[cols["t"]], True) if "t" in cols else np.full(len(rows), math.nan)
    except ValueError:
        return None
    if not np.isfinite(xyz).all() or np.isinf(t).any():
        return None
    if "label" in cols:
        labels = [c.strip() for c in columns[cols["label"]]]
        if "" in labels or len(set(labels)) != len(labels):
            return None
    else:
        labels = [f"P{i:06d}" for i in range(1, len(rows) + 1)]
    if "feature" in cols:
        features = [c.strip() or FEATURE_SURFACE for c in columns[cols["feature"]]]
    else:
        features = [FEATURE_SURFACE] * len(rows)
    if any(check_feature(f, datums) for f in set(features)):
        return None
    return labels, features, xyz, t, [no for no, _ in rows]


def parse_rows(path, rows, delim, header, cols, decimal, datums):
    """Labels, features, xyz, t and line numbers of the data rows; InputFileError at the
    first bad row."""
    with collector_paused():  # millions of row lists: the collector's passes cost 5x the parse
        fast = parse_columns(rows, delim, header, cols, decimal, datums)
    if fast is not None:
        return fast
    n_cols = len(header)
    ix, iy, iz = cols["x"], cols["y"], cols["z"]
    il, ifeat, it = cols.get("label"), cols.get("feature"), cols.get("t")
    labels, features, xyz, ts, line_of = [], [], [], [], []
    seen: dict[str, int] = {}
    valid_features: dict[str, None] = {}
    cells_of = (
        (lambda s: [c.strip().strip('"') for c in s.split()])
        if delim is None
        else (lambda s: [c.strip() for c in s.split(delim)])
    )
    for no, s in rows:
        cells = split_row(s, delim) if '"' in s else cells_of(s)
        if len(cells) != n_cols:
            raise InputFileError(
                path, "", f"expected {n_cols} values ({', '.join(header)}), got {len(cells)}", no
            )
        try:
            p = (
                number(cells[ix], decimal),
                number(cells[iy], decimal),
                number(cells[iz], decimal),
            )
        except ValueError:
            bad = next(c for c in (cells[ix], cells[iy], cells[iz]) if not is_number(c, decimal))
            hint = " (decimal comma? pass decimal=',')" if re.fullmatch(r"-?\d+,\d+", bad) else ""
            raise InputFileError(
                path, "", f"coordinate {bad!r} is not a number{hint}", no
            ) from None
        if not all(map(math.isfinite, p)):
            raise InputFileError(path, "", "NaN or infinity in the coordinates", no)
        t = math.nan
        if it is not None and cells[it]:
            try:
                t = number(cells[it], decimal)
            except ValueError:
                raise InputFileError(path, "t", f"time {cells[it]!r} is not a number", no) from None
            if not math.isfinite(t):
                raise InputFileError(
                    path, "t", "time must be finite (leave it empty if unknown)", no
                )
        if il is not None:
            label = cells[il]
            if not label:
                raise InputFileError(path, "label", "empty label", no)
            if label in seen:
                raise InputFileError(
                    path, "label", f"duplicate label {label!r} (first on line {seen[label]})", no
                )
        else:
            label = f"P{len(labels) + 1:06d}"
        seen[label] = no
        feature = cells[ifeat] if ifeat is not None and cells[ifeat] else FEATURE_SURFACE
        if feature not in valid_features:
            problem = check_feature(feature, datums)
            if problem:
                raise InputFileError(path, "feature", problem, no)
            valid_features[feature] = None
        labels.append(label)
        features.append(feature)
        xyz.append(p)
        ts.append(t)
        line_of.append(no)
    return labels, features, xyz, ts, line_of


def is_number(cell: str, decimal: str) -> bool:
    try:
        number(cell, decimal)
    except ValueError:
        return False
    return True
