"""Reading the small JSON documents of the fitting package (markups, guides) with one-line errors."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def read_json_object(path: str | Path, error: type[ValueError], what: str) -> dict[str, Any]:
    """The JSON object in `path`, or `error` naming the file and the problem (missing, unreadable, not an object)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8-sig"))  # a byte-order mark (Windows editors) is fine
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"{path}: not a readable {what} ({exc})") from None
    if not isinstance(doc, dict):
        raise error(f"{path}: not a {what} (the file holds a JSON {type(doc).__name__}, not an object)")
    return doc
