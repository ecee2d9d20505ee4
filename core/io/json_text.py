"""JSON text to Python values, with every way the text can be unreadable a ValueError.

``json.loads`` raises ValueError for bad syntax (``JSONDecodeError``) and for an integer of
more than 4300 digits (int()'s own limit), but RecursionError for arrays or objects nested
deeper than the parser goes ("[" * 100000): a reader that handles ValueError let that one
escape as a traceback.
"""

from __future__ import annotations

import json
from typing import Any


def loads(text: str | bytes) -> Any:
    """``json.loads(text)``; ValueError (its message the reason) for anything unreadable."""
    try:
        return json.loads(text)
    except RecursionError:
        raise ValueError("nested too deeply") from None
