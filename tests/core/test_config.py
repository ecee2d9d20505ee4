"""The rig configuration: defaults load, bad files are refused with key and reason."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from core.config import CONFIG_DIR, ConfigError, RigConfig, load_config, parse_config


def test_default_and_modern_rigs_load():
    seed = load_config()
    modern = load_config(CONFIG_DIR / "rig_modern.toml")
    assert seed.camera.rate_hz == 50 and modern.camera.rate_hz == 120
    assert math.isclose(seed.camera.horizontal_fov_deg, 40.0, abs_tol=0.05)
    assert seed.tracer.max_chi2 == 2.5 and seed.tracer.max_trace_age_s == 0.6


def test_toml_file_matches_model_defaults():
    # The file documents the defaults; a drift between them is a bug.
    assert load_config().model_dump() == RigConfig().model_dump()


def _refused(tmp_path, name: str, toml: str, match: str) -> None:
    """A rig file ``name`` with ``toml`` is refused with a message matching ``match``."""
    p = tmp_path / name
    p.write_text(toml)
    with pytest.raises(ConfigError, match=match):
        load_config(p)


def test_bad_value_names_key(tmp_path):
    _refused(tmp_path, "bad.toml", "[camera]\nrate_hz = -5\n",
             r"bad.toml: camera.rate_hz: .*greater than 0")


def test_unknown_key_refused(tmp_path):
    _refused(tmp_path, "typo.toml", "[tracer]\nmax_chi = 3\n",
             r"tracer.max_chi: Extra inputs are not permitted")


def test_not_toml_and_missing(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text("[camera\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "nope.toml")


@pytest.mark.parametrize("toml, key", [
    ("[workspace]\nx_max_m = inf\n", "workspace.x_max_m"),
    ("[workspace]\nv_max_mps = inf\n", "workspace.v_max_mps"),
    ("[robot]\nwatchdog_s = inf\n", "robot.watchdog_s"),
    ("[table]\nz_surface_m = nan\n", "table.z_surface_m"),
    ("[calibration]\noptical_axis_px = [inf, 75.4]\n", "calibration.optical_axis_px.0"),
])
def test_infinite_and_nan_values_are_refused_naming_the_key(tmp_path, toml, key):
    """An infinite limit is no limit (x_max_m = inf let the setpoint limiter walk the robot
    to x = 24 m); NaN passes every bound check by comparing false."""
    _refused(tmp_path, "nonfinite.toml", toml, rf"nonfinite.toml: {key}: .*finite")


@pytest.mark.parametrize("toml, key", [
    ('[camera]\nrate_hz = "50"\n', "camera.rate_hz"),
    ("[camera]\nwidth_px = true\n", "camera.width_px"),
    ('[vision]\nroi = "no"\n', "vision.roi"),
    ("[vision]\nroi = 0\n", "vision.roi"),
])
def test_a_file_is_as_strict_about_types_as_the_api(tmp_path, toml, key):
    _refused(tmp_path, "types.toml", toml, rf"types.toml: {key}: Input should be a valid")


@pytest.mark.parametrize("section, key, value", [
    ("predictor.ekf", "horizon_s", 1e300), ("predictor.ekf", "integrate_step_s", 1e-12),
    ("predictor.kalman", "predict_step_s", 1e-12), ("robot", "cycle_s", 1e-9),
    ("can", "heartbeat_period_s", 1e-9), ("sim.ball", "dt_s", 1e-12),
])
def test_values_that_would_stall_a_frame_are_refused(section, key, value):
    """Steps per prediction or per cycle grow without bound as a step shrinks or a horizon
    grows: the loop would never finish a frame."""
    data: dict = {}
    d = data
    for part in section.split("."):
        d = d.setdefault(part, {})
    d[key] = value
    with pytest.raises(ConfigError, match=rf"{section}\.{key}: Input should be"):
        parse_config(data)


def test_empty_bom_and_directory_files(tmp_path):
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    with pytest.raises(ConfigError, match=r"empty\.toml: no settings in the file"):
        load_config(empty)
    bom = tmp_path / "bom.toml"
    bom.write_text("\ufeff[camera]\nrate_hz = 60\n", encoding="utf-8")
    assert load_config(bom).camera.rate_hz == 60
    with pytest.raises(ConfigError, match="is a directory"):
        load_config(tmp_path)


def test_workspace_order_and_park_checked():
    with pytest.raises(ConfigError, match="x_min_m"):
        parse_config({"workspace": {"x_min_m": 1.0, "x_max_m": 0.5}})
    with pytest.raises(ConfigError, match="park_xyz_m"):
        parse_config({"workspace": {"park_xyz_m": [5.0, 0.0, 0.0]}})


def test_hit_stroke_must_fit_the_workspace():
    """The stroke is the robot's own move (no setpoint limiter sees it): a stroke from the
    park depth beyond y_max is refused, naming both keys."""
    with pytest.raises(ConfigError, match=r"robot.stroke_depth_m \(0.3\).*y_max_m \(0.25\)"):
        parse_config({"robot": {"stroke_depth_m": 0.3}})
    ok = parse_config({"robot": {"stroke_depth_m": 0.25}})
    assert ok.robot.stroke_depth_m == 0.25


def test_camera_source_discriminated_union():
    cfg = parse_config({"camera": {"source": {"type": "opencv", "device": 2}}})
    assert cfg.camera.source.type == "opencv" and cfg.camera.source.device == 2
    with pytest.raises(ConfigError, match=r"camera\.source"):
        parse_config({"camera": {"source": {"type": "webcam"}}})


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_rate_validation_never_crashes(rate):
    try:
        cfg = parse_config({"camera": {"rate_hz": rate}})
    except ConfigError as err:
        assert "camera.rate_hz" in str(err)
    else:
        assert 0 < cfg.camera.rate_hz <= 2000


@pytest.mark.parametrize("value", ["[20, 110]", "[0, 110, 240]", "[-1, 110, 240]", '"orange"'])
def test_a_bad_ball_colour_names_the_key(tmp_path, value):
    p = tmp_path / "colour.toml"
    p.write_text(f"[vision]\nball_colour_bgr = {value}\n")
    with pytest.raises(ConfigError, match=r"vision\.ball_colour_bgr"):
        load_config(p)
    p.write_text("[vision]\nball_colour_bgr = [20, 110, 240]\n")
    assert load_config(p).vision.ball_colour_bgr == (20.0, 110.0, 240.0)
