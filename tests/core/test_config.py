"""The rig configuration: defaults load, bad files are refused with key and reason."""

from __future__ import annotations

import math

import numpy as np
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


def test_a_derivative_corner_too_low_to_build_the_pid_is_refused(tmp_path):
    """5e-324 passed as > 0 and divided by zero building the robot PID."""
    _refused(tmp_path, "d.toml", "[control]\npid_d_hz = 5e-324\n",
             r"d.toml: control.pid_d_hz: Input should be greater than or equal to 0.01")


def test_a_negative_seed_is_refused_naming_the_key(tmp_path):
    """It passed the file and failed later in numpy ("expected non-negative integer")."""
    _refused(tmp_path, "neg.toml", "[sim]\nseed = -1\n",
             r"neg.toml: sim.seed: Input should be greater than or equal to 0")


def test_an_endless_integer_or_endless_nesting_is_not_valid_toml(tmp_path):
    """int()'s 4300-digit limit and the parser's recursion escaped as a bare ValueError
    and a RecursionError."""
    _refused(tmp_path, "long.toml", "[sim]\nseed = " + "9" * 4301 + "\n",
             r"long.toml: not valid TOML: Exceeds the limit \(4300 digits\)")
    _refused(tmp_path, "deep.toml", "x = " + "[" * 5000 + "\n",
             r"deep.toml: not valid TOML")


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


def _one(section: str, key: str, value) -> dict:
    """The config data with ``section.key = value`` alone."""
    data: dict = {}
    d = data
    for part in section.split("."):
        d = d.setdefault(part, {})
    d[key] = value
    return data


@pytest.mark.parametrize("section, key, value", [
    ("predictor.ekf", "horizon_s", 1e300), ("predictor.ekf", "integrate_step_s", 1e-12),
    ("predictor.kalman", "predict_step_s", 1e-12), ("robot", "cycle_s", 1e-9),
    ("can", "heartbeat_period_s", 1e-9), ("sim.ball", "dt_s", 1e-12),
])
def test_values_that_would_stall_a_frame_are_refused(section, key, value):
    """Steps per prediction or per cycle grow without bound as a step shrinks or a horizon
    grows: the loop would never finish a frame."""
    with pytest.raises(ConfigError, match=rf"{section}\.{key}: Input should be"):
        parse_config(_one(section, key, value))


@pytest.mark.parametrize("section, key, value", [
    ("control", "tracking_p_x", 1e200), ("control", "tracking_scale", 1e5),
    ("predictor", "gate_sigma", 1e308), ("predictor.kalman", "q_vel_m2ps2", 1e308),
    ("predictor", "camera_robot_delay_s", 1e9), ("predictor", "robot_extrapolation_s", 2.0),
    ("sim.launcher", "sample_rate_hz", 1e9),
    # 1e307: the camera's poll overflowed computing the oldest frame to keep, every frame
    ("camera", "max_frame_age_s", 1e307), ("sim", "seed", 2**32),
])
def test_absurd_magnitudes_are_refused_naming_the_key(section, key, value):
    """A gain of 1e200 times a scale of 1e200 overflowed into an infinite setpoint; a key
    with no physical range of its own is refused above SANE_MAX, a delay beyond the loop's
    robot history too."""
    with pytest.raises(ConfigError, match=rf"{section}\.{key}: Input should be less than"):
        parse_config(_one(section, key, value))


@pytest.mark.parametrize("section, lo, hi, a, b", [
    ("predictor.ekf", "restitution_min", "restitution_max", 0.95, 0.8),
    ("predictor.ekf", "drag_coefficient_min", "drag_coefficient_max", 0.6, 0.3),
    ("predictor.ekf", "friction_min", "friction_max", 0.3, 0.1),
    ("sim.launcher", "speed_min_mps", "speed_max_mps", 10.0, 5.0),
])
def test_an_inverted_range_is_refused_naming_both_ends(section, lo, hi, a, b):
    data = _one(section, lo, a)
    d = data
    for part in section.split("."):
        d = d[part]
    d[hi] = b
    with pytest.raises(ConfigError, match=rf"{section}\.{lo} \({a}\) is above "
                                          rf"{section}\.{hi} \({b}\)"):
        parse_config(data)
    d[lo], d[hi] = b, a
    assert parse_config(data) is not None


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
    with pytest.raises(ConfigError, match=r"^/dev/null: not a regular file"):
        load_config("/dev/null")  # it exists: not "no such config file"


def test_workspace_order_and_park_checked():
    with pytest.raises(ConfigError, match="x_min_m"):
        parse_config({"workspace": {"x_min_m": 1.0, "x_max_m": 0.5}})
    with pytest.raises(ConfigError, match="park_xyz_m"):
        parse_config({"workspace": {"park_xyz_m": [5.0, 0.0, 0.0]}})


def test_the_workspace_must_be_within_what_the_can_protocol_can_carry():
    """configs/robot.dbc's SETPOINT signals span +-2 m: beyond, every setpoint there (park
    included) failed to encode at run time, on every tick."""
    with pytest.raises(ConfigError, match=r"workspace.x_max_m \(2.5 m\).*SETPOINT x range "
                                          r"\[-2, 2\] m \(robot.dbc\)"):
        parse_config({"workspace": {"x_max_m": 2.5, "park_xyz_m": [2.2, 0.0, 0.2]}})
    ok = parse_config({"workspace": {"x_max_m": 2.0}})
    assert ok.workspace.x_max_m == 2.0


def test_the_feedback_period_is_whole_cycles_and_inside_its_timeout():
    """The robot reports at the end of a cycle (core.sim.robot_node: every n-th)."""
    with pytest.raises(ConfigError, match=r"feedback_period_s \(0.02\) must be a whole "
                                          r"number of cycles \(cycle_s = 0.014\)"):
        parse_config({"robot": {"feedback_period_s": 0.02}})
    ok = parse_config({"robot": {"feedback_period_s": 0.042}})
    assert ok.robot.feedback_every_cycles() == 3
    with pytest.raises(ConfigError, match=r"can.feedback_timeout_s \(0.5\) must exceed two "
                                          r"robot.feedback_period_s \(0.28\)"):
        parse_config({"robot": {"feedback_period_s": 0.28}})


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


# SPEC's numbers as literals: test_toml_file_matches_model_defaults only checks that the
# file and the models agree, so a change made in both places would pass it.
SPEC_DEFAULTS = [
    # section 2: frames, table, workspace, ball, paddle
    ("workspace.x_min_m", -0.75), ("workspace.x_max_m", 0.75),
    ("workspace.z_min_m", -0.10), ("workspace.z_max_m", 0.60),
    ("table.z_surface_m", -0.15),
    ("table.near_edge_y_m", 0.25), ("table.length_m", 2.74), ("table.width_m", 1.525),
    ("table.net_height_m", 0.1525),
    ("camera.lens_offset_m", (0.0, 0.0, 0.12)),
    ("paddle.size_m", 0.20), ("ball.radius_m", 0.020), ("ball.mass_kg", 0.0027),
    # section 1: robot cycle (ZOH) and position feedback 14 ms, camera 50 Hz
    ("robot.cycle_s", 0.014), ("robot.feedback_period_s", 0.014), ("camera.rate_hz", 50.0),
    ("camera.latency_s", 0.135), ("predictor.camera_robot_delay_s", 0.140),
    ("robot.plant_wn_hz", 1.5), ("robot.rod_resonance_hz", 7.5),
    # section 3: tracer defaults in seed pixels (scaled by lambda_p / 366, areas by its square)
    ("tracer.min_m00_seed_px2", 15.0), ("tracer.min_fill", 0.75),
    ("tracer.min_trace_length", 4),  # "trace length > 3"
    ("tracer.max_vert_accel_seed_px", -0.001), ("tracer.max_trace_age_s", 0.600),
    ("tracer.max_step_u_seed_px", 50.0), ("tracer.max_step_v_seed_px", 50.0),
    ("tracer.max_chi2", 2.5),
    # section 4: the seed's Kalman filter
    ("predictor.kalman.meas_var_m2", 2.5e-3), ("predictor.kalman.q_pos_m2", 2.5e-3),
    ("predictor.kalman.q_vel_m2ps2", 0.25),
    # section 1 / 5: tracking PD (X, Z) and robot PID
    ("control.tracking_p_x", 0.57), ("control.tracking_d_hz_x", 0.50),
    ("control.tracking_p_z", 0.43), ("control.tracking_d_hz_z", 0.45),
    ("control.pid_p", 1.0), ("control.pid_i_hz", 0.45), ("control.pid_d_hz", 0.75),
    # section 8: the simulator's bounce restitution
    ("sim.ball.restitution", 0.88),
]


@pytest.mark.parametrize("cfg", [load_config(), RigConfig()], ids=["file", "models"])
def test_the_factory_calibration_is_measured_not_the_simulators_truth(cfg):
    """The shipped [calibration] is what the procedures find on the simulated camera: near
    its truth, within each procedure's accuracy, but not copied from it."""
    cal, cam = cfg.calibration, cfg.camera
    from core.sim.camera import optical_axis_pixel

    axis = np.subtract(optical_axis_pixel(cam), (cam.width_px / 2, cam.height_px / 2))
    found = [cal.image_distance_px, cal.kappa, *cal.optical_axis_px, *cal.lens_offset_m,
             cal.table_z_m]
    truth = [cam.image_distance_px, cam.kappa, *axis, *cam.lens_offset_m, cfg.table.z_surface_m]
    assert not any(f == t for f, t in zip(found, truth, strict=True)), (found, truth)
    tol = [0.5, 0.005, 0.5, 0.5, 0.002, 0.01, 0.002, 0.001]
    assert np.all(np.abs(np.subtract(found, truth)) <= tol), (found, truth)


def _get(cfg, dotted: str):
    for part in dotted.split("."):
        cfg = getattr(cfg, part)
    return cfg


@pytest.mark.parametrize(("key", "value"), SPEC_DEFAULTS, ids=[k for k, _ in SPEC_DEFAULTS])
def test_spec_defaults_in_the_file_and_the_models(key, value):
    for cfg in (load_config(), RigConfig()):
        got = _get(cfg, key)
        if isinstance(value, tuple):
            assert tuple(got) == pytest.approx(value, abs=1e-12), key
        else:
            assert type(got) is type(value) and got == pytest.approx(value, rel=1e-12), key


def test_spec_constants_and_the_seed_pixel_scale():
    from core.config import SEED_IMAGE_DISTANCE_PX
    from core.frames import GRAVITY_MPS2

    assert GRAVITY_MPS2 == 9.81
    assert SEED_IMAGE_DISTANCE_PX == 366.0  # the seed camera's lambda_p (SPEC section 3)
    cfg = load_config()
    assert cfg.paddle.half_size_m == pytest.approx(0.10)
    assert cfg.camera.frame_period_s == pytest.approx(0.020)
    assert cfg.camera.seed_scale == pytest.approx(879.3 / 366.0)
    assert cfg.calibration.seed_scale == pytest.approx(cfg.calibration.image_distance_px / 366.0)


@pytest.mark.parametrize("toml, match", [
    ("[reference]\nhsv_lo = [150, 200, 90]\nhsv_hi = [140, 255, 255]\n",
     r"reference: .*hsv_lo .* must not exceed hsv_hi"),
    ("[reference]\nhsv_hi = [190, 255, 255]\n", r"reference.hsv_hi.0: .*less than or equal to 179"),
    ("[reference]\nmarkers_xyz_m = [[0.0, 4.0, 0.5], [0.05, 4.0, 0.5]]\n",
     r"reference: .*less than 0.1 m apart"),
    ("[reference]\nmarkers_xyz_m = [[0.0, 0.2, 0.5], [0.5, 4.0, 0.5]]\n",
     r"reference: .*markers_xyz_m\[0\] is at y = 0.2 m"),
    ("[reference]\nmarkers_xyz_m = [[0.0, 4.0, 0.5]]\n", r"reference.markers_xyz_m: .*at least 2"),
    ("[sim.reference]\nmarkers_xyz_m = [[0.0, 4.0, 0.5], [0.0, 4.0, 0.55]]\n",
     r"sim.reference: .*less than 0.1 m apart"),
    ("[sim.reference]\nradius_m = 0\n", r"sim.reference.radius_m: .*greater than 0.005"),
])
def test_bad_reference_markers_are_refused_naming_the_key(tmp_path, toml, match):
    _refused(tmp_path, "ref.toml", toml, match)


def test_the_reference_rig_differs_from_the_default_only_by_its_markers():
    ref = load_config(CONFIG_DIR / "rig_reference.toml").model_dump()
    base = load_config().model_dump()
    assert ref["reference"]["enabled"] and not base["reference"]["enabled"]
    # the product's places are the survey's: where they stand, seen through the factory
    # calibration (its lens offset 6 mm off in Y)
    np.testing.assert_allclose(ref["reference"]["markers_xyz_m"],
                               ref["sim"]["reference"]["markers_xyz_m"], atol=6e-3)
    assert base["sim"]["reference"]["markers_xyz_m"] == ()
    for d in (ref, base):
        d.pop("name")
        d["reference"].pop("enabled")
        d["reference"].pop("markers_xyz_m")
        d["sim"]["reference"].pop("markers_xyz_m")
    assert ref == base
