"""CSV artifacts as tables: a pandas DataFrame when pandas is installed, otherwise a plain
dict of columns."""

from __future__ import annotations

import csv
import io
from typing import Any, Dict, List, Optional


def pandas_available() -> bool:
    try:
        import pandas  # noqa: F401
    except ImportError:
        return False
    return True


def _cell(text: str) -> Any:
    """A CSV cell as a number where it is one: int, then float, else the string; an empty
    cell is None."""
    if text == "":
        return None
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def columns(text: str) -> Dict[str, List[Any]]:
    """The columns of a CSV text with a header row: `{name: [value per row]}` in the file's
    column order, numbers parsed (int where the cell is an integer, float otherwise)."""
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        return {}
    header, body = rows[0], rows[1:]
    out: Dict[str, List[Any]] = {name: [] for name in header}
    for n, row in enumerate(body, start=2):
        if len(row) != len(header):
            raise ValueError(
                f"line {n} has {len(row)} fields, the header has {len(header)}"
            )
        for name, value in zip(header, row):
            out[name].append(_cell(value))
    return out


def table(text: str, use_pandas: Optional[bool]) -> Any:
    """`text` (CSV with a header) as a DataFrame (`use_pandas` True, or None with pandas
    installed) or as `columns(text)` (`use_pandas` False, or None without pandas)."""
    if use_pandas is None:
        use_pandas = pandas_available()
    if not use_pandas:
        return columns(text)
    import pandas

    return pandas.read_csv(io.StringIO(text))
