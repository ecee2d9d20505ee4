"""The appliance's process settings (pydantic-settings, environment prefix ``PONGBOT_``).

These are *deployment* settings (where to listen, who may operate, where data lives), not the
rig description (that is ``core.config.RigConfig``, loaded from ``config_path``).

Access policy:
    * ``dev_mode`` unset -> development mode exactly when the rig is fully simulated
      (camera source ``sim`` and CAN interface ``virtual``).
    * development mode: an empty ``operator_token`` is replaced by a random one, which
      ``pongbot serve`` prints at start.
    * outside development mode an empty, short or well-known default token is refused
      (``SettingsError``) - the appliance does not start.
"""

from __future__ import annotations

import secrets
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from core.config import RigConfig

#: Tokens nobody may use outside development mode.
DEFAULT_TOKENS = frozenset({"", "changeme", "change-me", "operator", "admin", "secret",
                            "password", "token", "pongbot"})
MIN_TOKEN_LEN = 12


class SettingsError(ValueError):
    """Unsafe or inconsistent settings; the message names the variable."""


class Settings(BaseSettings):
    """Environment: PONGBOT_HOST, PONGBOT_PORT, PONGBOT_VISER_PORT, PONGBOT_OPERATOR_TOKEN,
    PONGBOT_CONFIG_PATH, PONGBOT_DATA_DIR, PONGBOT_DEV_MODE, PONGBOT_PREVIEW_HZ."""

    model_config = SettingsConfigDict(env_prefix="PONGBOT_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    viser_port: int = Field(8080, ge=0, le=65535)
    #: the address the browser uses for the viser iframe; "" -> same host as the page
    viser_public_url: str = ""
    operator_token: str = ""
    config_path: Path | None = None
    data_dir: Path = Path("data")
    dev_mode: bool | None = None
    preview_hz: float = Field(15.0, gt=0, le=120)
    telemetry_hz: float = Field(30.0, ge=25, le=200)
    scene: bool = True
    #: raise the loop process's priority by this (nice -N) when allowed; 0 = leave it
    loop_priority: int = Field(10, ge=0, le=19)
    #: the loop's tick thread under SCHED_FIFO at this priority when allowed (1-99);
    #: 0 = the normal policy (nice only), the default: on the simulated rig the robot node
    #: shares the loop process and it faulted HEARTBEAT_LOSS more often under it (README)
    loop_rt_priority: int = Field(0, ge=0, le=99)
    #: how long the supervisor waits for the loop to answer a command
    command_timeout_s: float = Field(2.0, gt=0, le=30)

    def resolved(self, cfg: RigConfig) -> Settings:
        """A copy with ``dev_mode`` decided and the token checked (or generated in dev mode).

        Raises SettingsError outside development mode when the token is missing or a default.
        """
        dev = self.dev_mode
        if dev is None:
            dev = cfg.simulated
        token = self.operator_token.strip()
        if not dev:
            if token.lower() in DEFAULT_TOKENS:
                raise SettingsError(
                    "PONGBOT_OPERATOR_TOKEN: a real operator token is required outside "
                    "development mode (it is empty or a well-known default)")
            if len(token) < MIN_TOKEN_LEN:
                raise SettingsError(
                    f"PONGBOT_OPERATOR_TOKEN: must be at least {MIN_TOKEN_LEN} characters "
                    "outside development mode")
        elif not token:
            token = secrets.token_urlsafe(12)
        return self.model_copy(update={"dev_mode": dev, "operator_token": token})
