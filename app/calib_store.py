"""Versioned, validated, atomically written calibration storage with roll-back.

Layout under ``<data_dir>/calibration/`` (``CalibrationStore``; the same under
``<data_dir>/robot_model/`` for ``RobotModelStore``, one ``RobotModelConfig`` -- the
product's robot model, e.g. an identified plant -- per version):
    v0001.json, v0002.json, ...   one ``CalibrationConfig`` per version (never rewritten)
    active.json                   {"active": N, "history": [..., N]} (0 = the rig file's own)

Every write goes to a temporary file in the same directory, is fsync'ed and then renamed
over the target (``os.replace`` is atomic on POSIX), so a crash leaves either the old or
the new state, never a torn file. A version that fails validation is refused with the
field and the reason and nothing on disk changes. Roll-back re-activates the version that
was active before the current one.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import re
import threading
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

from pydantic import BaseModel, ValidationError

from core.config import CalibrationConfig, RobotModelConfig, format_validation_error
from core.io import json_text
from core.io.atomic import atomic_write_text


class CalibrationError(ValueError):
    """A calibration was refused or a version does not exist; the message says why."""


class VersionNotFound(CalibrationError):
    """No stored version of that number (the API's 404; a file that is there but cannot be
    read is a plain CalibrationError)."""


#: The largest version number (a 300-digit one would make a file name the OS refuses).
MAX_VERSION = 10**9 - 1


#: A version file's name: v0001.json ... v9999.json, v10000.json, ... (ASCII digits)
_VERSION_FILE = re.compile(r"v([0-9]{4,})\.json", re.ASCII)


class VersionStore:
    """Versions of one pydantic record type (with ``version`` and ``created`` fields) in
    ``<root>/<subdir>/``. Version 0 is the rig file's own (``base``)."""

    record_type: type[BaseModel] = CalibrationConfig
    subdir = "calibration"
    label = "calibration"

    def __init__(self, root: Path, base: BaseModel):
        self.dir = Path(root) / self.subdir
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except (FileExistsError, NotADirectoryError):
            blocker = next(p for p in (Path(root), self.dir) if p.exists() and not p.is_dir())
            raise CalibrationError(
                f"{self.dir}: the {self.label} store must be a directory, and {blocker} is "
                "a file: give the data directory (--data-dir, PONGBOT_DATA_DIR) another "
                "place") from None
        except OSError as err:
            raise CalibrationError(f"{self.dir}: the {self.label} store cannot be made "
                                   f"({err.strerror or err})") from None
        self.base = base.model_copy(update={"version": 0})
        self._lock = threading.Lock()

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """Exclusive across threads (the lock) and processes (``flock`` on ``.lock``: a
        ``pongbot calibrate --save`` next to a serving appliance): the next version number
        and the history are read, changed and written back under it."""
        with self._lock, open(self.dir / ".lock", "a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    # ------------------------------------------------------------------ reading
    def _pointer(self) -> dict:
        """``{"active": N, "history": [..., N]}`` from active.json, checked strictly
        (integers that are stored versions or 0; the history ends at the active one)."""
        p = self.dir / "active.json"
        if not p.is_file():
            return {"active": 0, "history": [0]}
        try:
            data = json_text.loads(p.read_text(encoding="utf-8"))
        except (ValueError, OSError) as err:
            raise CalibrationError(f"{p}: unreadable pointer file: {err}") from None

        def version(v) -> bool:
            return isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= MAX_VERSION

        if not isinstance(data, dict) or not version(data.get("active")):
            raise CalibrationError(f"{p}: unreadable pointer file: 'active' must be a "
                                   f"version number (an integer 0 .. {MAX_VERSION})")
        hist = data.get("history")
        if not isinstance(hist, list) or not hist or not all(version(v) for v in hist) \
                or hist[-1] != data["active"]:
            raise CalibrationError(f"{p}: unreadable pointer file: 'history' must be a list "
                                   f"of version numbers ending with the active one")
        act = data["active"]
        if act != 0 and not self._path(act).is_file():
            raise CalibrationError(f"{p}: points at {self.label} version {act}, which has no "
                                   f"file {self._path(act).name}")
        return {"active": act, "history": hist}

    def _path(self, version: int) -> Path:
        return self.dir / f"v{version:04d}.json"

    def versions(self) -> list[int]:
        found = (_VERSION_FILE.fullmatch(p.name) for p in self.dir.glob("v*.json"))
        return [0, *sorted(int(m.group(1)) for m in found if m)]

    def get(self, version: int):
        if version == 0:
            return self.base
        if not 0 < version <= MAX_VERSION:
            raise VersionNotFound(f"{self.label} version {version} does not exist (versions "
                                  f"are 0 .. {MAX_VERSION})")
        p = self._path(version)
        if not p.is_file():
            raise VersionNotFound(f"{self.label} version {version} does not exist")
        try:
            rec = self.record_type.model_validate_json(p.read_text(encoding="utf-8"))
        except ValidationError as err:
            raise CalibrationError(format_validation_error(err, str(p))) from None
        except (OSError, UnicodeDecodeError) as err:
            raise CalibrationError(f"{p}: unreadable: {err}") from None
        if rec.version != version:
            raise CalibrationError(f"{p}: says version {rec.version}, not {version} (a file "
                                   f"copied over another?)")
        return rec

    @property
    def active_version(self) -> int:
        return self._pointer()["active"]

    def active(self):
        return self.get(self.active_version)

    def listing(self) -> list[dict]:
        """Every version (created, active); one that no longer reads is listed with the
        reason in ``created`` rather than hiding the others (activating it is refused)."""
        act = self.active_version
        rows = []
        for v in self.versions():
            try:
                created = self.get(v).created
            except CalibrationError as err:
                created = f"unreadable: {err}"
            rows.append({"version": v, "created": created, "active": v == act})
        return rows

    def check_active(self):
        """The active record; CalibrationError if it cannot be read, saying how to recover
        (the appliance does not run on a calibration it cannot read)."""
        try:
            return self.active()
        except CalibrationError as err:
            ptr = self.dir / "active.json"
            raise CalibrationError(
                f"the active stored {self.label} cannot be used: {err}. Fix or restore that "
                f"file, or point {ptr} at another version (moving {self.dir} away starts "
                f"from the rig file's own {self.label})") from None

    # ------------------------------------------------------------------ writing
    def validate(self, data: dict):
        """Validate a record body (``version``/``created`` are assigned here)."""
        body = {k: v for k, v in data.items() if k not in ("version", "created")}
        try:
            return self.record_type.model_validate({**body, "version": 0, "created": "new"})
        except ValidationError as err:
            raise CalibrationError(format_validation_error(err, self.label)) from None

    def next_version(self) -> int:
        v = max(self.versions()) + 1
        if v > MAX_VERSION:
            raise CalibrationError(f"no {self.label} version number left (the last is "
                                   f"{MAX_VERSION}): archive {self.dir}")
        return v

    def stamped(self, calib, note: str = ""):
        """``calib`` as ``save`` would store it now (the next version, created = time +
        note), e.g. to apply it before storing it with ``save(rec, as_is=True)``."""
        stamp = datetime.now(UTC).isoformat(timespec="seconds")
        return calib.model_copy(update={"version": self.next_version(),
                                        "created": f"{stamp} {note}".strip()})

    def save(self, calib, note: str = "", *, as_is: bool = False):
        """Store ``calib`` as a new version and make it active; returns the stored record.
        ``as_is``: ``calib`` is already ``stamped`` (refused if its version is no longer
        the next one). The pointer file is read before anything is written: if it cannot
        be, nothing on disk changes."""
        with self._locked():
            ptr = self._pointer()
            if as_is:
                if calib.version != self.next_version():
                    raise CalibrationError(f"{self.label} version {calib.version} is taken; "
                                           f"the next one is {self.next_version()}")
                rec = calib
            else:
                rec = self.stamped(calib, note)
            self.record_type.model_validate(rec.model_dump())  # re-check the final record
            atomic_write_text(self._path(rec.version), rec.model_dump_json(indent=2))
            self._activate_locked(rec.version, ptr)
            return rec

    def _activate_locked(self, version: int, ptr: dict | None = None) -> None:
        """Make ``version`` active (``ptr``: the pointer as just read under the lock)."""
        ptr = ptr if ptr is not None else self._pointer()
        hist = ptr["history"]
        if hist and hist[-1] == version:
            return  # already active: a roll-back must still go to the one before
        hist = [*hist, version][-100:]
        atomic_write_text(self.dir / "active.json",
                          json.dumps({"active": version, "history": hist}))

    def activate(self, version: int):
        with self._locked():
            calib = self.get(version)
            self._activate_locked(version)
            return calib

    def _rolled_back(self, hist: list[int]) -> list[int]:
        """The history without its active version (repeats of it too: a pointer written
        before activating the active version was a no-op); CalibrationError if nothing
        earlier was active."""
        out = list(hist)
        while out and out[-1] == hist[-1]:
            out.pop()
        if not out:
            raise CalibrationError(f"nothing to roll back to: no earlier {self.label} was "
                                   "active")
        return out

    def previous(self) -> int:
        """The version a roll-back would activate."""
        return self._rolled_back(self._pointer()["history"])[-1]

    def rollback(self, expect: int | None = None):
        """Re-activate the version before the active one and return it. ``expect``: the
        version the caller worked out (``previous()``) and applied already: refused
        (CalibrationError, nothing written) if the history has changed since and a
        roll-back would now activate another one, so the store never ends up on a
        version other than the one the loop took."""
        with self._locked():
            hist = self._rolled_back(self._pointer()["history"])
            if expect is not None and hist[-1] != expect:
                raise CalibrationError(
                    f"the {self.label} history changed meanwhile (another roll-back or "
                    f"activation): a roll-back now goes to version {hist[-1]}, not "
                    f"{expect}; reload and try again")
            calib = self.get(hist[-1])
            atomic_write_text(self.dir / "active.json",
                              json.dumps({"active": hist[-1], "history": hist}))
            return calib


class CalibrationStore(VersionStore):
    """Versions of ``CalibrationConfig``. Version 0 is the rig file's calibration (``base``)."""

    record_type = CalibrationConfig
    subdir = "calibration"
    label = "calibration"

    def __init__(self, root: Path, base: CalibrationConfig):
        super().__init__(root, base)


class RobotModelStore(VersionStore):
    """Versions of the product's robot model (``RobotModelConfig``, config ``robot_model``).
    Version 0 is the rig file's. A belief only: the physical robot (config ``robot``, the
    simulator's truth) is never stored here; the running loop takes a new one hot."""

    record_type = RobotModelConfig
    subdir = "robot_model"
    label = "robot model"

    def __init__(self, root: Path, base: RobotModelConfig):
        super().__init__(root, base)
