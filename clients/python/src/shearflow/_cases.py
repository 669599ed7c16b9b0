"""Cases given as a dict or as a path to a `.toml` or `.json` file.

The service reads JSON only (`application/json`; anything else is 415): a TOML file is read
here and sent as the equivalent JSON, as `shearflow submit` does. The server parses,
validates and plans what it gets and lists every problem with its JSON pointer, so nothing is
checked here beyond what it takes to make JSON.
"""

from __future__ import annotations

import datetime
import json
import os
import sys
from pathlib import Path
from typing import Any, Mapping, Union

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python < 3.11 only
    import tomli as tomllib

CaseLike = Union[Mapping[str, Any], str, "os.PathLike[str]"]


def _toml_value(value: Any) -> Any:
    # TOML has dates and times, JSON does not; a case has none, so one in a case file is sent
    # as its ISO text and the server names the field it does not belong in.
    if isinstance(value, (datetime.date, datetime.time)):
        return value.isoformat()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def _dumps(document: Any, what: str) -> bytes:
    try:
        text = json.dumps(document, allow_nan=False, default=_toml_value)
    except ValueError as e:
        if "Out of range float" in str(e):
            raise ValueError(f"{what} holds a NaN or an infinity, which JSON cannot carry") from e
        raise ValueError(f"{what} cannot be written as JSON: {e}") from e
    except TypeError as e:
        raise TypeError(f"{what} cannot be written as JSON: {e}") from e
    return text.encode("utf-8")


def _path_of(case: Any) -> Path:
    if isinstance(case, str) and case.lstrip().startswith(("{", "[")):
        raise TypeError(
            "a case is a dict or a path to a .toml or .json file; for JSON text, pass "
            "json.loads(text)"
        )
    if not isinstance(case, (str, os.PathLike)):
        raise TypeError(
            f"a case is a dict or a path to a .toml or .json file, not {type(case).__name__}"
        )
    return Path(case)


def load_case(case: CaseLike) -> Any:
    """The case as a JSON document (dict for a well-formed file)."""
    if isinstance(case, Mapping):
        return dict(case)
    path = _path_of(case)
    suffix = path.suffix.lower()
    if suffix == ".toml":
        with open(path, "rb") as f:
            try:
                return tomllib.load(f)
            except tomllib.TOMLDecodeError as e:
                raise ValueError(f"{path}: not valid TOML: {e}") from e
    if suffix == ".json":
        text = path.read_text(encoding="utf-8")
        try:
            return json.loads(text)
        except ValueError as e:
            raise ValueError(f"{path}: not valid JSON: {e}") from e
    raise ValueError(f"{path}: a case file ends in .toml or .json")


def case_body(case: CaseLike) -> bytes:
    """The request body (JSON bytes) of a case."""
    if isinstance(case, Mapping):
        return _dumps(dict(case), "the case")
    path = _path_of(case)
    if path.suffix.lower() == ".json":
        # Sent as written: the server's 400 for a syntax error names line and column.
        return path.read_bytes()
    return _dumps(load_case(path), str(path))


def dumps(document: Any, what: str) -> bytes:
    """JSON bytes of a request document (NaN and infinities refused with a clear error)."""
    return _dumps(document, what)
