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


def test_activating_the_active_version_leaves_the_roll_back_where_it_was(store):
    """Activating version 2 twice more made the history [0, 1, 2, 2, 2]: a roll-back then
    "succeeded" into 2 again. A pointer file written that way still rolls back to 1."""
    store.save(store.validate({"image_distance_px": 900.0}))
    store.save(store.validate({"image_distance_px": 910.0}))
    store.activate(2)
    store.activate(2)
    assert json.loads((store.dir / "active.json").read_text())["history"] == [0, 1, 2]
    assert store.previous() == 1 and store.rollback().version == 1
    atomic_write_text(store.dir / "active.json",
                      json.dumps({"active": 2, "history": [0, 1, 2, 2, 2]}))
    assert store.previous() == 1 and store.rollback().version == 1
    assert store.active_version == 1
    atomic_write_text(store.dir / "active.json", json.dumps({"active": 2, "history": [2, 2]}))
    with pytest.raises(CalibrationError, match="nothing to roll back"):
        store.rollback()
    assert store.active_version == 2


def test_a_rollback_expecting_a_version_refuses_if_the_history_changed(store):
    """``rollback(expect=v)``: the route applied ``v`` to the loop already; if the history
    changed meanwhile (another roll-back, an activation) the store would go elsewhere: it
    refuses and writes nothing instead."""
    for idp in (900.0, 910.0, 920.0):
        store.save(store.validate({"image_distance_px": idp}))
    before = (store.dir / "active.json").read_text()
    with pytest.raises(CalibrationError, match=r"changed meanwhile.*version 2, not 1"):
        store.rollback(expect=1)
    assert (store.dir / "active.json").read_text() == before
    assert store.rollback(expect=2).version == 2 and store.active_version == 2
    assert store.rollback(expect=1).version == 1 and store.previous() == 0


def test_a_data_directory_that_is_a_file_is_refused_naming_it(tmp_path):
    f = tmp_path / "afile"
    f.write_text("keep")
    with pytest.raises(CalibrationError, match=rf"the calibration store must be a directory, "
                                               rf"and {f} is a file"):
        CalibrationStore(f, CalibrationConfig())
    (tmp_path / "calibration").write_text("keep")
    with pytest.raises(CalibrationError, match=rf"and {tmp_path / 'calibration'} is a file"):
        CalibrationStore(tmp_path, CalibrationConfig())
    assert f.read_text() == (tmp_path / "calibration").read_text() == "keep"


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


@pytest.mark.parametrize("text, why", [
    ('{"active": 1.9, "history": [0, 1]}', "'active' must be a version number"),
    ('{"active": true, "history": [0, 1]}', "'active' must be a version number"),
    ('{"active": 1, "history": "101"}', "'history' must be a list"),
    ('{"active": 1, "history": [0, 2]}', "ending with the active one"),
    ('[1]', "'active' must be a version number"),
    # (a RecursionError and a bare ValueError escaped before)
    ("[" * 100_000, "nested too deeply"),
    ('{"active": ' + "1" * 4301 + "}", "Exceeds the limit"),
])
def test_a_pointer_file_is_read_strictly(store, text, why):
    store.save(store.validate({"image_distance_px": 900.0}))
    (store.dir / "active.json").write_text(text)
    with pytest.raises(CalibrationError, match=why):
        _ = store.active_version


def test_a_save_with_an_unreadable_pointer_writes_nothing(store):
    store.save(store.validate({"image_distance_px": 900.0}))
    (store.dir / "active.json").write_text("{not json")
    before = sorted(p.name for p in store.dir.iterdir())
    with pytest.raises(CalibrationError, match="pointer"):
        store.save(store.validate({"image_distance_px": 910.0}))
    assert sorted(p.name for p in store.dir.iterdir()) == before


def test_versions_beyond_9999_and_a_file_that_names_another_version(store):
    rec = store.validate({"image_distance_px": 900.0})
    atomic_write_text(store._path(9999), rec.model_copy(update={"version": 9999})
                      .model_dump_json())
    a = store.save(rec)
    b = store.save(store.validate({"image_distance_px": 910.0}))
    assert (a.version, b.version) == (10000, 10001)
    assert store.get(10000).image_distance_px == 900.0 and store.versions()[-2:] == [10000,
                                                                                     10001]
    (store.dir / "v0003.json").write_text(store.get(10000).model_dump_json())
    with pytest.raises(CalibrationError, match="says version 10000, not 3"):
        store.get(3)


def test_stored_nan_and_infinity_are_refused(store):
    store.save(store.validate({"image_distance_px": 900.0}))
    p = store._path(1)
    p.write_text(p.read_text().replace('"image_distance_px": 900.0',
                                       '"image_distance_px": NaN'))
    with pytest.raises(CalibrationError, match="image_distance_px"):
        store.get(1)
    with pytest.raises(CalibrationError, match="table_z_m"):
        store.validate({"table_z_m": float("inf")})


_SAVER = """
import sys
from pathlib import Path
from app.calib_store import CalibrationStore
from core.config import CalibrationConfig
s = CalibrationStore(Path(sys.argv[1]), CalibrationConfig())
for i in range(25):
    s.save(s.validate({"image_distance_px": 800.0 + i}), note=sys.argv[2])
"""


def test_two_processes_saving_at_once_lose_nothing(tmp_path):
    """``pongbot calibrate --save`` next to a serving appliance: every save is a version of
    its own and in the history (the store's lock holds across processes)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root)}
    kids = [subprocess.Popen([sys.executable, "-c", _SAVER, str(tmp_path), tag], cwd=root,
                             env=env) for tag in ("A", "B")]
    assert [k.wait(120) for k in kids] == [0, 0]
    s = CalibrationStore(tmp_path, CalibrationConfig())
    assert s.versions() == list(range(51))
    hist = json.loads((s.dir / "active.json").read_text())["history"]
    assert hist == list(range(51))
    notes = [s.get(v).created.split()[-1] for v in range(1, 51)]
    assert notes.count("A") == notes.count("B") == 25


def test_an_unreadable_version_is_named_and_listed_not_hidden(store):
    store.save(store.validate({"image_distance_px": 900.0}))
    store.save(store.validate({"image_distance_px": 910.0}))
    bad = store.dir / "v0001.json"
    bad.write_bytes(b"\xff\xfe not text")
    rows = store.listing()  # the others are still listed, the broken one says why
    assert [r["version"] for r in rows] == [0, 1, 2]
    assert rows[1]["created"].startswith("unreadable:") and str(bad) in rows[1]["created"]
    assert store.active().image_distance_px == 910.0
    store.check_active()  # the active one reads: fine
    with pytest.raises(CalibrationError, match=r"v0001\.json: unreadable"):
        store.activate(1)
    assert store.active_version == 2  # nothing changed
    bad.write_text('{"image_distance_px": "abc"}')
    store.activate(0)
    (store.dir / "active.json").write_text('{"active": 1, "history": [0, 1]}')
    with pytest.raises(CalibrationError) as err:
        store.check_active()
    msg = str(err.value)
    assert str(bad) in msg and "image_distance_px" in msg and "active.json" in msg


def test_atomic_write_leaves_old_content_on_failure(tmp_path):
    p = tmp_path / "x.json"
    atomic_write_text(p, json.dumps({"v": 1}))

    with pytest.raises(TypeError):
        atomic_write_text(p, 12345)  # not text: the write fails inside the temp file
    assert json.loads(p.read_text()) == {"v": 1}
    assert [f.name for f in tmp_path.iterdir()] == ["x.json"]


#: the child: saves big calibrations (plus activations and roll-backs) in a tight loop
_WRITER = r"""
import sys
from pathlib import Path
from app.calib_store import CalibrationStore
from core.config import CalibrationConfig

store = CalibrationStore(Path(sys.argv[1]), CalibrationConfig())
note = "x" * 400_000  # ~0.4 MB per version: each write takes a while
print("ready", flush=True)
i = 0
while True:
    i += 1
    store.save(store.validate({"image_distance_px": 800.0 + i % 100}), note=f"{i} {note}")
    if i % 3 == 0:
        store.rollback()
    elif i % 5 == 0:
        store.activate(max(store.versions()) - 1)
"""


def test_kill_during_writes_leaves_nothing_half_written(tmp_path):
    """SIGKILL a writer at random moments: after each kill a fresh store on the directory
    loads, its active version parses and validates, every listed version parses and no
    temp file is taken for a version."""
    import os
    import random
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root)}
    rng = random.Random(7)
    seen_versions = 0
    for _ in range(5):
        child = subprocess.Popen([sys.executable, "-c", _WRITER, str(tmp_path)], cwd=root,
                                 env=env, stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout.readline().strip() == "ready"
            time.sleep(rng.uniform(0.02, 0.3))
        finally:
            child.send_signal(signal.SIGKILL)
            child.wait(10)
        assert child.returncode == -signal.SIGKILL  # killed mid-loop, not finished
        fresh = CalibrationStore(tmp_path, CalibrationConfig())
        act = fresh.active()
        CalibrationConfig.model_validate(act.model_dump())
        assert act.version == fresh.active_version
        listed = fresh.versions()
        for v in listed:
            assert fresh.get(v).version == v
        assert [r["version"] for r in fresh.listing()] == listed
        names = {p.name for p in fresh.dir.iterdir()}
        versions = {f"v{v:04d}.json" for v in listed if v}
        assert versions <= names
        assert all(n in versions or n in ("active.json", ".lock") or n.endswith(".tmp")
                   for n in names)
        seen_versions = max(seen_versions, len(listed))
    assert seen_versions > 3  # the writer did write (the kills were during real work)


def test_robot_model_store_versions_validation_and_rollback(tmp_path):
    from app.calib_store import RobotModelStore
    from core.config import RobotModelConfig

    base = RobotModelConfig()
    store = RobotModelStore(tmp_path, base)
    assert store.dir.name == "robot_model" and store.active() == base
    with pytest.raises(CalibrationError, match="plant_wn_hz"):
        store.validate({**base.model_dump(), "plant_wn_hz": -1.0})
    with pytest.raises(CalibrationError, match="cycle_s"):  # the physical robot's, not a model's
        store.validate({**base.model_dump(), "cycle_s": 0.01})
    assert store.versions() == [0]  # a refused model writes nothing
    rec = store.save(store.validate({**base.model_dump(), "plant_wn_hz": 1.6}),
                     note="identified")
    assert rec.version == 1 and "identified" in rec.created
    assert RobotModelStore(tmp_path, base).active().plant_wn_hz == 1.6  # persisted
    assert store.rollback() == base and store.active_version == 0
    assert store.activate(1).plant_wn_hz == 1.6
    with pytest.raises(CalibrationError, match="robot model version 9 does not exist"):
        store.get(9)
    # a calibration store beside it is unaffected
    assert CalibrationStore(tmp_path, CalibrationConfig()).versions() == [0]
    assert isinstance(store.get(1), RobotModelConfig)
    # a record stamped before it is stored (applied to the loop first) is stored as it is;
    # one whose version was taken meanwhile is refused
    st = store.stamped(store.validate({**base.model_dump(), "plant_zeta": 0.6}), "identified")
    assert st.version == 2 and "identified" in st.created
    assert store.save(st, as_is=True) == st and store.get(2) == st and store.active_version == 2
    with pytest.raises(CalibrationError, match="version 2 is taken"):
        store.save(st, as_is=True)


def test_a_pointer_at_a_version_no_file_name_can_hold_is_refused(store):
    # a 300-digit version would make a file name the OS refuses (ENAMETOOLONG): named, no
    # OSError out of the store
    (store.dir / "active.json").write_text(
        json.dumps({"active": 10**300, "history": [0, 10**300]}))
    with pytest.raises(CalibrationError, match="'active' must be a version number"):
        _ = store.active_version
