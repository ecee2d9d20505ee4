"""Z_table from bounces (truth: table.z_surface_m of the simulator; the recorded tracks)."""

from pathlib import Path

import numpy as np
import pytest

from core.calib.result import CalibrationError
from core.calib.table_height import table_height, tracks_from_csv
from core.sim.launcher import Launcher

DATA = Path(__file__).resolve().parents[4] / "shared" / "data" / "launcher_tracks.csv"


@pytest.fixture(scope="module")
def sim_tracks():
    from core.config import load_config

    cfg = load_config()
    rng = np.random.default_rng(0)
    out = []
    for tr in Launcher(cfg, seed=5).tracks(12):
        t, z = tr.t_s[::4], tr.xyz_m[::4, 2]  # 200 Hz -> 50 Hz camera rate
        out.append((t, z + rng.normal(0, 0.003, z.shape)))  # 3 mm measurement noise
    return cfg, out


def test_simulated_bounces_give_the_table_within_1_cm(sim_tracks):
    cfg, tracks = sim_tracks
    res = table_height(tracks, cfg.ball.radius_m)
    assert res.accepted, res.reason
    assert res.value == pytest.approx(cfg.table.z_surface_m, abs=0.01)
    assert res.details["n_bounces"] >= 5


@pytest.mark.skipif(
    not DATA.is_file(),
    reason=("needs the recorded tracks ../shared/data/launcher_tracks.csv beside the checkout"
            " (CI and the project machines have them)"))
def test_recorded_tracks_give_the_documented_table_height():
    res = table_height(tracks_from_csv(DATA), 0.020)
    assert res.accepted, res.reason
    assert res.value == pytest.approx(-0.15, abs=0.01)


def test_no_bounces_refused():
    t = np.linspace(0, 0.5, 30)
    z = 0.3 - 4.9 * t**2  # falling, never bouncing
    with pytest.raises(CalibrationError, match="bounce"):
        table_height([(t, z)], 0.02)


def test_scattered_bounces_refused():
    rng = np.random.default_rng(1)
    tracks = []
    for _ in range(6):
        zt = rng.uniform(-0.4, 0.1)  # the "table" moves: no consistent height
        t = np.linspace(0, 0.6, 31)
        tb = 0.3
        z = np.where(t < tb, zt + 0.02 + 3.0 * (tb - t) - 4.9 * (tb - t) ** 2 * 0,
                     zt + 0.02 + 2.5 * (t - tb) - 4.9 * (t - tb) ** 2)
        tracks.append((t, z))
    res = table_height(tracks, 0.02)
    assert not res.accepted and "poor quality" in res.reason


def test_bad_track_arrays_refused():
    with pytest.raises(CalibrationError, match="increase"):
        table_height([(np.array([0, 1, 1, 2, 3.0]), np.zeros(5))], 0.02)


@pytest.mark.parametrize("body, why", [
    ("0,0.010,0,1.0,0.2\n0,0.000,0,1.0,0.2\n", ":3: time goes backwards"),
    ("0,0.000,0,1.0,0.2,note\n", ":2: extra columns"),
    ("0,0.000,0,1.0,nan\n", ":2: z is not finite"),
    ("", ":2: no tracks"),
])
def test_a_track_file_is_read_by_the_products_reader(tmp_path, body, why):
    """The table-height calibration reads tracks with ``read_tracks``: its rules and its
    line-numbered reasons, not a looser reader of its own."""
    p = tmp_path / "t.csv"
    p.write_text("track_id,t,x,y,z\n" + body)
    with pytest.raises(CalibrationError, match=why):
        tracks_from_csv(str(p))


def test_bounces_seen_briefly_before_the_contact_do_not_bias_the_table_up():
    """Tracks entering view 1-3 samples before the contact: the lowest sample stood in for
    the contact, always above it (every bounce 0.4-15 mm high, the table 6 mm high,
    accepted: the spread check cannot see a one-way bias). Now a side of 2 points gets
    gravity's parabola and a side of 1 drops the bounce, counted."""
    g, r, zt = 9.81, 0.02, -0.15
    zc = zt + r
    rng = np.random.default_rng(2)
    tracks = []
    for _ in range(40):
        t = np.arange(0, 0.7, 0.02) + rng.random() / 50
        d = t - 0.3
        z = np.where(d < 0, zc - 2.5 * d - 0.5 * g * d * d, zc + 0.9 * 2.5 * d - 0.5 * g * d * d)
        z = z + rng.normal(0, 0.002, t.shape)
        start = np.searchsorted(t, 0.3) - rng.integers(1, 4)
        tracks.append((t[start:], z[start:]))
    res = table_height(tracks, r)
    assert res.accepted, res.reason
    assert abs(res.value - zt) < 0.002
    assert res.details["dropped_bounces"] > 0
