"""The operator's changes to the running configuration, kept across restarts of the appliance.

``<data_dir>/settings.json`` (``SettingsStore``)::

    {"base": "<sha256 of the rig file's settings>", "saved": "<UTC time>",
     "config": {<the running RigConfig without calibration and robot_model>}}

The running configuration changes through the API (the tracer's sliders, ``PUT
/api/config``, a procedure's or the identification's values taken by the running loop);
each change the loop took is written here (atomically: ``core.io.atomic``), and a change
back to the rig file's own values removes the file. ``calibration`` and ``robot_model`` are
not in it: they have their own versioned stores (``app.calib_store``), which win at start.

At start (``app.api.open_stores``) the stored settings are the ones to run when they were
made over the same rig file, i.e. when ``base`` is the digest of the rig file's settings
now. An edited rig file (or another one, ``--config``) wins: the old changes are moved
aside to ``settings.set-aside-<time>.json`` (left in place if the directory is read-only)
and the start says so. A file that cannot be
read or does not validate is refused, naming it and the way out, as a stored calibration
version is.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from datetime import UTC, datetime
from pathlib import Path

from app.calib_store import CalibrationError
from core.config import ConfigError, RigConfig, parse_config
from core.io import json_text
from core.io.atomic import atomic_write_text

#: The sections that have their own versioned stores (never in the settings file).
VERSIONED_SECTIONS = ("calibration", "robot_model")
FILE_NAME = "settings.json"


class KeptSettingsError(CalibrationError):
    """The settings file cannot be used; the message names it and the way out (refused at
    start like an unreadable calibration version)."""


def settings_of(cfg: RigConfig) -> dict:
    """The configuration without its versioned sections, as JSON data."""
    return cfg.model_dump(mode="json", exclude=set(VERSIONED_SECTIONS))


def digest(cfg: RigConfig) -> str:
    """sha256 of ``settings_of(cfg)`` (canonical JSON: sorted keys)."""
    raw = json.dumps(settings_of(cfg), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(raw.encode()).hexdigest()


class SettingsStore:
    """``<root>/settings.json`` over the rig file's configuration ``base`` (module
    docstring)."""

    def __init__(self, root: Path, base: RigConfig) -> None:
        self.path = Path(root) / FILE_NAME
        self.base = base
        self._base_digest = digest(base)
        #: what ``load`` did with the file, one line for the start (None: nothing kept)
        self.note: str | None = None

    def _refuse(self, why: str) -> KeptSettingsError:
        return KeptSettingsError(f"{self.path}: {why}; move it away (or delete it) to start "
                                 "from the rig file's settings")

    def load(self) -> RigConfig:
        """The configuration to run: the stored settings over ``base`` (its versioned
        sections kept) when they were made over this rig file, else ``base``."""
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return self.base
        except (OSError, UnicodeDecodeError) as err:
            raise self._refuse(f"cannot be read ({getattr(err, 'strerror', None) or err})"
                               ) from None
        try:
            doc = json_text.loads(text)
        except ValueError as err:
            raise self._refuse(f"not valid JSON ({err})") from None
        if not (isinstance(doc, dict) and isinstance(doc.get("base"), str)
                and isinstance(doc.get("config"), dict)):
            raise self._refuse('not a settings file ({"base": ..., "config": {...}} expected)')
        if doc["base"] != self._base_digest:
            self.note = (f"the rig file's settings changed since the operator's changes of "
                         f"{doc.get('saved', '?')} were kept: starting from the rig file; "
                         f"{self.set_aside()}")
            return self.base
        data = dict(doc["config"])
        base = self.base.model_dump(mode="json", include=set(VERSIONED_SECTIONS))
        for name in VERSIONED_SECTIONS:
            if name in data:
                raise self._refuse(f"holds {name!r}, which has its own versioned store")
            data[name] = base[name]
        try:
            cfg = parse_config(data, self.path.name)
        except ConfigError as err:
            raise self._refuse(f"refused: {err}") from None
        self.note = f"starting from the operator's changes of {doc.get('saved', '?')} ({self.path})"
        return cfg

    def set_aside(self) -> str:
        """Move the kept settings to ``settings.set-aside-<time>.json``; where they are now,
        in words (a read-only data directory leaves them in place, and says so)."""
        aside = self.path.with_name(
            f"settings.set-aside-{datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')}.json")
        try:
            os.replace(self.path, aside)
        except FileNotFoundError:
            return "no settings were kept"
        except OSError as err:  # a read-only data directory: start all the same
            return (f"those changes could not be moved aside ({err.strerror or err}) and "
                    f"the next change replaces {self.path}")
        return f"those changes are in {aside}"

    def differs(self, cfg: RigConfig) -> bool:
        """Whether ``cfg``'s settings are not the rig file's (what ``save`` keeps)."""
        return digest(cfg) != self._base_digest

    def save(self, cfg: RigConfig) -> None:
        """Keep ``cfg``'s settings (OSError when the file cannot be written); the rig file's
        own settings remove the file instead."""
        if not self.differs(cfg):
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
            return
        doc = {"base": self._base_digest,
               "saved": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
               "config": settings_of(cfg)}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.path, json.dumps(doc, indent=1) + "\n")
