"""The operator page fixture shared by the browser tests: each test module defines its own
``appliance`` (the served appliance and its settings, started as that module needs it)."""

from __future__ import annotations

import pytest
from browser_helpers import operator_page


@pytest.fixture(scope="module")
def page(appliance):
    with operator_page(*appliance) as pg:
        yield pg
