"""app/settings.py: development vs production token policy."""

from __future__ import annotations

import pytest

from app.settings import Settings, SettingsError
from core.config import load_config


def real_rig():
    cfg = load_config()
    return cfg.model_copy(update={"can": cfg.can.model_copy(update={"interface": "socketcan",
                                                                     "channel": "can0"})})


def test_sim_rig_defaults_to_dev_mode_with_a_random_token():
    a = Settings().resolved(load_config())
    b = Settings().resolved(load_config())
    assert a.dev_mode is True and len(a.operator_token) >= 12
    assert a.operator_token != b.operator_token


def test_dev_mode_keeps_a_given_token():
    s = Settings(operator_token="mine-12345678").resolved(load_config())
    assert s.operator_token == "mine-12345678"


@pytest.mark.parametrize("token", ["", "changeme", "ADMIN", "  ", "short"])
def test_outside_dev_mode_a_default_or_weak_token_refuses_to_start(token):
    with pytest.raises(SettingsError, match="PONGBOT_OPERATOR_TOKEN"):
        Settings(operator_token=token).resolved(real_rig())
    with pytest.raises(SettingsError, match="PONGBOT_OPERATOR_TOKEN"):
        Settings(operator_token=token, dev_mode=False).resolved(load_config())


def test_outside_dev_mode_a_real_token_is_accepted():
    s = Settings(operator_token="a-long-booth-token-42").resolved(real_rig())
    assert s.dev_mode is False and s.operator_token == "a-long-booth-token-42"


def test_environment_variables(monkeypatch):
    monkeypatch.setenv("PONGBOT_PORT", "9123")
    monkeypatch.setenv("PONGBOT_OPERATOR_TOKEN", "from-the-env-1234")
    monkeypatch.setenv("PONGBOT_DEV_MODE", "false")
    s = Settings().resolved(load_config())
    assert s.port == 9123 and s.operator_token == "from-the-env-1234" and s.dev_mode is False
