"""app/calib_store.py: validated, versioned, atomic, roll-back."""

from __future__ import annotations

import json

import pytest

from app.calib_store import CalibrationError, CalibrationStore, atomic_write_text
from core.config import CalibrationConfig


@pytest.fixture
def store(tmp_path):
    return CalibrationStore(tmp_path, CalibrationConfig())


def test_version_zero_is_the_rig_files_calibration(store):
    assert store.versions() == [0] and store.active_version == 0
    assert store.active() == CalibrationConfig()


def test_save_versions_and_rollback(store):
    a = store.save(store.validate({"image_distance_px": 900.0}), note="first")
    b = store.save(store.validate({"image_distance_px": 910.0}))
    assert (a.version, b.version) == (1, 2)
    assert store.active().image_distance_px == 910.0 and "first" in store.get(1).created
    assert store.rollback().version == 1 and store.active_version == 1
    assert store.rollback().version == 0
    with pytest.raises(CalibrationError, match="nothing to roll back"):
        store.rollback()
    store.activate(2)
    assert store.active_version == 2 and store.previous() == 0
    # a new store on the same directory sees the same state (persisted)
    again = CalibrationStore(store.dir.parent, CalibrationConfig())
    assert again.active_version == 2 and again.versions() == [0, 1, 2]


def test_invalid_calibration_is_refused_and_nothing_written(store):
    with pytest.raises(CalibrationError, match="kappa"):
        store.validate({"kappa": 3.0})
    with pytest.raises(CalibrationError, match="focal"):
        store.validate({"focal": 3.0})
    assert store.versions() == [0] and not list(store.dir.glob("*.tmp"))


def test_unknown_version(store):
    with pytest.raises(CalibrationError, match="does not exist"):
        store.activate(7)
    assert store.active_version == 0


def test_corrupt_pointer_is_reported(store):
    (store.dir / "active.json").write_text("{not json")
    with pytest.raises(CalibrationError, match=r"active\.json"):
        _ = store.active_version


def test_atomic_write_leaves_old_content_on_failure(tmp_path):
    p = tmp_path / "x.json"
    atomic_write_text(p, json.dumps({"v": 1}))

    with pytest.raises(TypeError):
        atomic_write_text(p, 12345)  # not text: the write fails inside the temp file
    assert json.loads(p.read_text()) == {"v": 1}
    assert [f.name for f in tmp_path.iterdir()] == ["x.json"]
