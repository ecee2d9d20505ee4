"""Schema fuzzing (schemathesis 4) of the app's own OpenAPI document: generated requests,
valid and invalid, with and without the operator token, must never produce a 5xx, and
responses must match the documented schemas (status codes, bodies, Allow headers), and
schema-violating bodies must be refused. Bounded examples so it stays fast.

The appliance is served by uvicorn on a free port with a real supervisor and loop process
(the runtime test double). The MJPEG stream is left out (endless by design;
tests/app/test_api.py covers it)."""

from __future__ import annotations

import pytest
import schemathesis
from app_helpers import FAKE_RUNTIME, TOKEN, ServedApp, make_settings, wait_for
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import positive_data_acceptance

from app.api import create_app
from core.config import load_config


def _app(data_dir):
    return create_app(make_settings(data_dir), load_config(), runtime_path=FAKE_RUNTIME)


# the schema comes from the app object; building it does not start anything
schema = schemathesis.openapi.from_dict(_app("/tmp").openapi()).exclude(
    path="/api/preview.mjpg")


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    app = _app(tmp_path_factory.mktemp("fuzz"))
    with ServedApp(app) as s:
        wait_for(lambda: app.state.supervisor.latest_telemetry is not None)
        yield s


def _fuzz(n: int):
    return settings(max_examples=n, deadline=None, derandomize=True,
                    suppress_health_check=list(HealthCheck))


# positive_data_acceptance is left out: cross-field rules (workspace bounds ordered, stroke
# latency below its duration, ...) cannot be written in JSON Schema, so some schema-valid
# bodies are rightly refused with a 422 naming the field.
EXCLUDED = [positive_data_acceptance]
# PUT /api/config (the whole RigConfig) is costly to generate: fewer examples, own test.
# The procedure/identification runs (app/routes/calibration_procs.py, tested there) are
# seconds of CPU each: fuzzed here without the token only (they must refuse, never 5xx).
light = schema.exclude(path="/api/config", method="PUT").exclude(
    path_regex="^/api/(procedures|identify)", method="POST")
config_put = schema.include(path="/api/config", method="PUT")


@light.parametrize()
@_fuzz(8)
def test_no_server_errors_and_documented_responses(case, served):
    headers = {"X-Operator-Token": TOKEN} if case.method != "GET" else None
    case.call_and_validate(base_url=served.url, headers=headers, excluded_checks=EXCLUDED)


@config_put.parametrize()
@_fuzz(3)
def test_config_put_fuzz(case, served):
    case.call_and_validate(base_url=served.url, headers={"X-Operator-Token": TOKEN},
                           excluded_checks=EXCLUDED)


@schema.parametrize()
@_fuzz(3)
def test_no_server_errors_without_token(case, served):
    case.call_and_validate(base_url=served.url, checks=[not_a_server_error])
