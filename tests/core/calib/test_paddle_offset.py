"""Camera-to-paddle offset: a ball at a surveyed point, several robot poses, measured
through the simulator's renderer + the product's pose estimator (truth: lens_offset_m)."""

import numpy as np
import pytest

from core.calib.paddle_offset import paddle_offset
from core.calib.result import CalibrationError


def _measure(cfg, ball, lens):
    from core.pose.monocular import PoseEstimator
    from core.sim.camera import CameraRenderer
    from core.vision.blobs import find_blobs
    from core.vision.classify import HsvThreshold
    from core.vision.features import blob_features

    cfg.sim.camera.render_background = False
    cfg.sim.camera.occlusion_rate = 0.0
    cfg.sim.camera.distractor_rate = 0.0
    img, _ = CameraRenderer(cfg, 0).render(ball, lens, 0.0)
    b = find_blobs(HsvThreshold().classify(img))[0]
    return PoseEstimator(cfg).estimate(blob_features(b), 0.0).xyz_camera


def test_offset_recovered_from_rendered_views(rig):
    ball = np.array([0.05, 1.1, 0.30])
    off = np.array(rig.camera.lens_offset_m)
    poses = np.array([[0.0, 0.0, 0.2], [0.1, 0.0, 0.15], [-0.1, 0.0, 0.25], [0.05, 0.0, 0.1],
                      [-0.05, 0.0, 0.2]])
    meas = np.array([_measure(rig, ball, p + off) for p in poses])
    res = paddle_offset(ball, poses, meas)
    assert res.accepted, res.reason
    err = np.abs(np.array(res.value) - off)
    # X, Z from the image position: 5 mm; Y from the monocular range (the pose estimator's
    # ~2 % depth error at 1.1 m): 3 cm
    assert err[0] < 0.005 and err[2] < 0.005
    assert err[1] < 0.03


def test_too_few_poses_and_scatter_refused():
    with pytest.raises(CalibrationError, match="at least 3"):
        paddle_offset([0, 1, 0], np.zeros((2, 3)), np.zeros((2, 3)))
    rng = np.random.default_rng(0)
    r = rng.normal(0, 0.1, (5, 3))
    m = np.array([0, 1.0, 0.1]) + rng.normal(0, 0.1, (5, 3))  # unrelated to the poses
    res = paddle_offset([0, 1, 0.3], r, m)
    assert not res.accepted and "poor quality" in res.reason


def _survey(scale: float, poses, noise_m: float = 0.002, seed: int = 1):
    """Measurements of a ball at BALL from ``poses`` with the depth (m_y) scaled by
    ``scale`` (a lambda_p that much too high) and a little noise."""
    rng = np.random.default_rng(seed)
    off = np.array([0.0, 0.0, 0.12])
    m = BALL - np.asarray(poses) - off
    m[:, 1] *= scale
    return m + rng.normal(0.0, noise_m, m.shape)


BALL = np.array([0.05, 1.1, 0.30])


def test_a_wrong_image_distance_is_refused_from_poses_spread_in_depth():
    """A lambda_p 6 % high scales every depth by 1.06: with the poses all at one depth the
    offset's Y is 66 mm off with no scatter to show it; spread in depth, it is refused."""
    from core.calib.paddle_offset import SURVEY_POSES_M

    flat = np.array(SURVEY_POSES_M) * [1, 0, 1]
    res = paddle_offset(BALL, flat, _survey(1.06, flat))
    assert res.accepted and abs(res.value[1] - 0.0) > 0.05  # the pitfall
    assert "not checked" in res.details["depth_scale"]
    with pytest.raises(CalibrationError, match=r"image_distance_px looks 5.8% high"):
        paddle_offset(BALL, np.array(SURVEY_POSES_M), _survey(1.06, SURVEY_POSES_M))
    ok = paddle_offset(BALL, np.array(SURVEY_POSES_M), _survey(1.0, SURVEY_POSES_M))
    assert ok.accepted and abs(ok.details["depth_scale"] - 1.0) < 0.03
    assert np.abs(np.array(ok.value) - [0.0, 0.0, 0.12]).max() < 0.005


def test_one_misread_depth_at_one_depth_is_scatter_not_a_wrong_image_distance():
    """Poses at one depth, one of them reading the ball 15 cm deep (hidden in part): the
    measured depths spread, the poses' do not; refused for its scatter (the depth scale
    was fitted to it before and came out 0: "image_distance_px looks 1e17 % high")."""
    from core.calib.paddle_offset import SURVEY_POSES_M

    flat = np.array(SURVEY_POSES_M) * [1, 0, 1]
    m = _survey(1.0, flat)
    m[2, 1] += 0.15
    res = paddle_offset(BALL, flat, m)
    assert not res.accepted and "poor quality" in res.reason
    assert "not checked" in res.details["depth_scale"]


def test_a_ball_too_far_for_its_depth_is_refused_naming_the_distance():
    """The depth from the apparent size loses accuracy with the square of the distance:
    at 2.8 m a survey's offset Y was 60 mm off, accepted on 6 mm of scatter. With the
    calibration's lambda a ball imaged under 13 px in radius (1.35 m here) is refused."""
    from core.calib.paddle_offset import SURVEY_POSES_M

    lam = 879.3
    far = BALL + np.array([0.0, 1.7, 0.0])
    m = far - np.asarray(SURVEY_POSES_M) - [0.0, 0.0, 0.12]
    with pytest.raises(CalibrationError, match=r"the ball is 2.7\d m from the lens \(6.\d px "
                                               r"in radius\).*hang it within 1.35 m"):
        paddle_offset(far, np.array(SURVEY_POSES_M), m, image_distance_px=lam)
    assert paddle_offset(far, np.array(SURVEY_POSES_M), m).accepted  # without lambda: unseen
    near = paddle_offset(BALL, np.array(SURVEY_POSES_M), _survey(1.0, SURVEY_POSES_M),
                         image_distance_px=lam)
    assert near.accepted
