"""The launcher: reproducible, valid (net cleared, one bounce on the robot's half, crossing
Y = 0 toward -Y), within the configured speed/spin ranges, varied."""

from __future__ import annotations

import numpy as np
import pytest

from core.config import RigConfig
from core.io.tracks import read_tracks, write_tracks
from core.sim.launcher import KIND_NAMES, MARGIN_M, TRACK_END_Y_M, Launcher


@pytest.fixture(scope="module")
def rig_m() -> RigConfig:
    return RigConfig()


@pytest.fixture(scope="module")
def shots60(rig_m):
    launcher = Launcher(rig_m, seed=7)
    return launcher, launcher.shots(60)


def test_reproducible_from_the_seed_and_independent_of_batching(rig_m, shots60):
    _launcher, ref = shots60  # seed 7, drawn as one batch of 60
    b = Launcher(rig_m, seed=7)
    b_shots = b.shots(3) + b.shots(5)
    for sa, sb in zip(ref[:8], b_shots, strict=True):
        assert sa.kind == sb.kind and sa.index == sb.index
        np.testing.assert_allclose(sa.state0.pos_m, sb.state0.pos_m, atol=1e-12)
        np.testing.assert_allclose(sa.state0.vel_mps, sb.state0.vel_mps, atol=1e-9)
        np.testing.assert_allclose(sa.state0.spin_radps, sb.state0.spin_radps, atol=1e-12)
    other = Launcher(rig_m, seed=8)
    assert not np.allclose(other._draw(0).pos0, b._draw(0).pos0)


def test_every_shot_clears_the_net_lands_on_the_robot_half_and_crosses(rig_m, shots60):
    launcher, shots = shots60
    tb = rig_m.table
    for s in shots:
        tr = launcher.trajectory(s)
        assert not tr.hit_net
        b = tr.bounces[0]
        assert tb.near_edge_y_m + MARGIN_M - 2e-3 <= b.pos_m[1] <= tb.net_y_m - MARGIN_M + 2e-3
        assert abs(b.pos_m[0]) <= tb.width_m / 2 - MARGIN_M + 2e-3
        assert np.hypot(*(b.pos_m[:2] - s.bounce_target_xy)) < 2e-3
        # the net plane is crossed above the net (ball bottom over the top)
        i = np.flatnonzero(tr.pos_m[:, 1] < tb.net_y_m)[0]
        assert tr.pos_m[i - 1:i + 1, 2].min() - rig_m.ball.radius_m > (
            tb.z_surface_m + tb.net_height_m - 0.05)
        assert 2.9 - 1e-9 <= s.state0.pos_m[1] <= 3.4 + 1e-9
    tracks = launcher.tracks(0)
    assert tracks == []


def test_tracks_cross_y0_after_one_bounce_and_end_beyond_it(rig_m):
    launcher = Launcher(rig_m, seed=11)
    shots = launcher.shots(15)
    launcher2 = Launcher(rig_m, seed=11)
    tracks = launcher2.tracks(15)
    dt = 1.0 / rig_m.sim.launcher.sample_rate_hz
    for s, tr in zip(shots, tracks, strict=True):
        c = tr.crossing()
        assert c is not None
        assert tr.t_s[0] == 0.0
        np.testing.assert_allclose(np.diff(tr.t_s), dt, atol=1e-9)
        assert tr.xyz_m[-1, 1] < TRACK_END_Y_M <= tr.xyz_m[-2, 1]
        assert tr.velocity_at(c.t_s)[1] < 0
        bounces = s.trajectory.bounces
        assert bounces[0].t_s < c.t_s
        assert len(bounces) == 1 or bounces[1].t_s > c.t_s


def test_speed_and_spin_within_the_configured_ranges(rig_m, shots60):
    _launcher, shots = shots60
    lc = rig_m.sim.launcher
    speeds = np.array([s.speed_mps for s in shots])
    spins = np.array([np.linalg.norm(s.spin_rps) for s in shots])
    assert (speeds >= lc.speed_min_mps).all() and (speeds <= lc.speed_max_mps).all()
    assert (spins <= lc.spin_max_rps + 1e-9).all()
    for s in shots:
        assert np.linalg.norm(s.state0.vel_mps) == pytest.approx(s.speed_mps)
        np.testing.assert_allclose(s.state0.spin_radps, 2 * np.pi * s.spin_rps)
    # varied: every kind appears, a real spread of speed and spin
    assert {s.kind for s in shots} == set(KIND_NAMES)
    assert speeds.max() - speeds.min() > 5.0
    assert spins.max() > 40.0


def test_narrower_config_ranges_are_respected(rig_m):
    rig = rig_m.model_copy(deep=True)
    rig.sim.launcher.speed_min_mps = 6.0
    rig.sim.launcher.speed_max_mps = 8.0
    rig.sim.launcher.spin_max_rps = 20.0
    shots = Launcher(rig, seed=5).shots(12)
    for s in shots:
        assert 6.0 <= s.speed_mps <= 8.0
        assert np.linalg.norm(s.spin_rps) <= 20.0 + 1e-9


@pytest.mark.parametrize("section, key, value, reason", [
    ("launcher", "speed_max_mps", 3.1, "too slow to reach"),
    ("table", "near_edge_y_m", 50.0, "no aim found"),
])
def test_settings_that_leave_no_shot_are_refused_not_searched_for_ever(rig_m, section, key,
                                                                       value, reason):
    """A launcher that can hardly reach the table (or a table out of its reach) looped for
    ever in `sim-tracks`."""
    rig = rig_m.model_copy(deep=True)
    setattr(rig.sim.launcher if section == "launcher" else rig.table, key, value)
    launcher = Launcher(rig, seed=1)
    with pytest.raises(ValueError, match=rf"found 0 of 3 shots in \d+ candidates.*{reason}"):
        launcher.shots(3)
    assert launcher.candidates_tried <= 50 * 3 + 200 + 4 * 50


def test_spin_axes_match_the_shot_kind(rig_m, shots60):
    """Topspin kinds spin along Z x d (d: horizontal launch direction), backspin against."""
    _launcher, shots = shots60
    for s in shots:
        v = s.state0.vel_mps
        dh = np.array([v[0], v[1], 0.0]) / np.hypot(v[0], v[1])
        top = float(np.cross([0, 0, 1.0], dh) @ s.spin_rps)
        if s.kind in ("topspin", "drive"):
            assert top > 0, s
        elif s.kind == "backspin":
            assert top < 0, s
        elif s.kind == "sidespin":
            assert abs(s.spin_rps[2]) > 10.0


def test_tracks_write_and_read_back(rig_m, tmp_path):
    tracks = Launcher(rig_m, seed=2).tracks(4)
    path = tmp_path / "shots.csv"
    write_tracks(path, tracks)
    back = read_tracks(path)
    assert [t.track_id for t in back] == [0, 1, 2, 3]
    for a, b in zip(tracks, back, strict=True):
        np.testing.assert_allclose(a.xyz_m, b.xyz_m, atol=1e-6)
        assert a.crossing().t_s == pytest.approx(b.crossing().t_s, abs=1e-5)
