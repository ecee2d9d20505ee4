"""``core.io.json_text``: every unreadable JSON text is a ValueError naming why."""

from __future__ import annotations

import pytest

from core.io.json_text import loads


def test_values_read_as_json_loads_reads_them():
    assert loads('{"a": [1, 2.5, null]}') == {"a": [1, 2.5, None]}
    assert loads(b"[true]") == [True]


@pytest.mark.parametrize("text, why", [
    ("{not json", "Expecting property name"),
    ("[" * 100_000, "nested too deeply"),          # a RecursionError from json.loads
    ("1" * 4301, "Exceeds the limit (4300 digits)"),
])
def test_unreadable_text_is_a_value_error(text, why):
    with pytest.raises(ValueError, match=why.replace("(", r"\(").replace(")", r"\)")):
        loads(text)
