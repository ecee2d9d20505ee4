"""The operator page fixture shared by the browser tests, on the module's ``appliance`` (the
served appliance and its settings): by default the rig file on the runtime test double; a
module that needs another defines its own ``appliance``."""

from __future__ import annotations

import pytest
from app_helpers import FAKE_RUNTIME
from browser_helpers import operator_page, served_appliance


@pytest.fixture(scope="module")
def page(appliance):
    with operator_page(*appliance) as pg:
        yield pg


@pytest.fixture(scope="module")
def appliance(tmp_path_factory):
    """The rig file on the runtime test double (``FAKE_RUNTIME``), a fresh data directory
    per module."""
    with served_appliance(tmp_path_factory.mktemp("double"),
                          runtime_path=FAKE_RUNTIME) as served_and_settings:
        yield served_and_settings



@pytest.fixture
def fresh_page(page):
    """Another operator page, for a test that prepares it before it loads: a factory of
    (url, setup(page) called before ``goto``, e.g. routes); each page in a browser context
    of its own (its own localStorage), JS errors in ``.js_errors``, closed after the
    test."""
    opened = []

    def open_page(url: str, setup=None):
        pg = page.context.browser.new_page(viewport={"width": 1280, "height": 900})
        errors: list[str] = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        pg.js_errors = errors
        opened.append(pg)
        if setup is not None:
            setup(pg)
        pg.goto(url)
        return pg

    yield open_page
    for pg in opened:
        pg.close()
