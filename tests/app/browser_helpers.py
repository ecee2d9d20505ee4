"""What the browser tests share: Debian's Chromium launched by Playwright against an
appliance served on the real runtime (simulated rig), and a JSON GET on its API."""

from __future__ import annotations

import contextlib
import json
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
from app_helpers import ServedApp, make_settings, wait_for

from app.api import create_app
from core.config import load_config

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"]
OUT = Path(__file__).resolve().parents[2] / "test-output"


def api(url: str, path: str) -> dict:
    with urllib.request.urlopen(url + path, timeout=10) as r:
        return json.loads(r.read())


@contextlib.contextmanager
def served_appliance(data_dir: Path, cfg=None, runtime_path: str | None = None,
                     **settings_kw) -> Iterator[tuple[ServedApp, object]]:
    """The appliance (real core.runtime.RigRuntime, or the loop process ``runtime_path``
    names: the test double) served on a free port with the rig ``cfg`` (default:
    configs/rig.toml), once telemetry flows; yields (served, settings)."""
    settings = make_settings(data_dir, **settings_kw)
    kw = {} if runtime_path is None else {"runtime_path": runtime_path}
    app = create_app(settings, cfg if cfg is not None else load_config(), **kw)
    with ServedApp(app) as served:
        wait_for(lambda: app.state.supervisor.latest_telemetry is not None, 60)
        yield served, settings


@contextlib.contextmanager
def operator_page(served: ServedApp, settings) -> Iterator[object]:
    """The operator page, token in the URL, in headless Chromium; JS errors collected in
    ``page.js_errors``."""
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} missing: the README's test command installs it")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            pg = browser.new_page(viewport={"width": 1280, "height": 900})
            errors: list[str] = []
            pg.on("pageerror", lambda e: errors.append(str(e)))
            pg.goto(f"{served.url}/#token={settings.operator_token}")
            pg.js_errors = errors
            yield pg
        finally:
            browser.close()
