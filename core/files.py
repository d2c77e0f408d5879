"""Reading user files with errors that name the file and what was expected."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from elps.errors import InputError


def read_text(path: str | Path, what: str, expected: str, encoding: str = "utf-8") -> str:
    """The text of ``path``; InputError '<path>: <what> not found; expected <expected>' etc."""
    path = Path(path)
    try:
        return path.read_text(encoding=encoding)
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found; expected {expected}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the {what} ({exc}); expected {expected}") from None


def read_json(path: str | Path, what: str) -> Any:
    """Parsed JSON of ``path``; a syntax error names the file and the line."""
    text = read_text(path, what, "a JSON file")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: line {exc.lineno}: not valid JSON ({exc.msg})") from None
