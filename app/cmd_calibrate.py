"""``pongbot calibrate PROCEDURE ...``: run one calibration procedure (``core.calib``) on
given files or, by default, on data the simulator renders for it, print the result and
whether it was accepted (exit 0) or refused with the reason (exit 3). ``--save DIR`` stores
an accepted result as a new calibration version (``app.calib_store``) under DIR.

Procedures: image-distance, distortion, optical-axis, table-height, delay, delay-markers,
reference-survey, colour, offset, table-bounce.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from app.arg_types import positive_m, seed
from core.io import json_text

PROCS = ("image-distance", "distortion", "optical-axis", "table-height", "delay",
         "delay-markers", "reference-survey", "colour", "offset", "table-bounce")
#: CalibrationConfig fields a procedure's result may be saved into.
STORABLE = {"image_distance_px", "kappa", "optical_axis_px", "lens_offset_m", "table_z_m",
            "table_bounce"}
#: procedures whose result is not one (--save is refused before they run), and where it goes
NOT_STORABLE = {
    "delay": "predictor.camera_robot_delay_s, a configuration setting: apply it on the page "
             "(the identification's proposals) or in the rig file",
    "delay-markers": "a configuration setting: the page applies it to the running loop",
    "reference-survey": "the reference markers' places, configuration settings: the page "
                        "applies them to the running loop",
    "colour": "a colour table: write it with --out (or train one with `pongbot "
              "train-colour`), or run the colour procedure on the page, which stores it "
              "with the calibration",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("procedure", choices=PROCS)
    p.add_argument("--image", help="image file (image-distance, colour)")
    p.add_argument("--images", nargs="+", help="checkerboard image files (distortion)")
    p.add_argument("--before", help="image before the forward move (optical-axis)")
    p.add_argument("--after", help="image after the forward move (optical-axis)")
    p.add_argument("--length", type=positive_m, default=0.60, help="bar length Lc (m)")
    p.add_argument("--distance", type=positive_m, default=0.90, help="bar distance Yc (m)")
    p.add_argument("--pattern", default="9x6", help="checkerboard inner corners CxR")
    p.add_argument("--square", type=positive_m, default=0.025, help="checkerboard square (m)")
    p.add_argument("--tracks", help="track CSV (table-height)")
    p.add_argument("--report", help="identification report.json (delay)")
    p.add_argument("--ball", nargs="+", default=[], help="ball clicks col,row (colour)")
    p.add_argument("--background", nargs="+", default=[],
                   help="background clicks col,row (colour)")
    p.add_argument("--out", help="write the accepted colour table to this .npz (colour); "
                                 "point [calibration] colour_table or [vision] "
                                 "classifier_path at it")
    p.add_argument("--shots", type=int, default=150,
                   help="simulated launcher shots played in ekf mode (table-bounce)")
    p.add_argument("--duration", type=float, default=20.0,
                   help="the simulated robot's sweep (s, 5-120) with the reference markers "
                        "in view (delay-markers, reference-survey; the rig's [sim.reference] "
                        "must have them)")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--save", help="calibration data dir: store an accepted result")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def _read_image(path: str) -> np.ndarray:
    import cv2

    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"{path}: not a readable image")
    return img


def _pairs(items: list[str], what: str) -> np.ndarray:
    try:
        return np.array([[float(v) for v in s.split(",")] for s in items]).reshape(-1, 2)
    except ValueError:
        raise ValueError(f"{what}: give clicks as col,row (e.g. 320,240)") from None


def _image_distance(cfg, a):
    from core.calib.image_distance import image_distance_from_image
    from core.sim.scene_objects import render_bar

    img = (_read_image(a.image) if a.image else
           render_bar(cfg, a.length, a.distance, width_m=0.02, noise_sigma=2.0,
                      seed=a.seed).image)
    cal = cfg.calibration
    return image_distance_from_image(img, a.length, a.distance, kappa=cal.kappa,
                                     lambda_guess_px=cal.image_distance_px)


#: The fewest inner corners per side OpenCV's checkerboard finder takes ("Both width and
#: height of the pattern should have bigger than 2": a cv2.error, a 500 before).
MIN_PATTERN_SIDE = 3


def parse_pattern(text: str) -> tuple[int, int]:
    """A checkerboard's inner corners "CxR" -> (C, R); ValueError when it is not that."""
    c, r = (int(v) for v in text.lower().split("x"))
    return c, r


def check_pattern(text: str) -> tuple[int, int]:
    """``parse_pattern``, and at least MIN_PATTERN_SIDE inner corners a side; ValueError
    naming what is wrong."""
    try:
        c, r = parse_pattern(text)
    except ValueError:
        raise ValueError(f"pattern must look like 9x6, got {text!r}") from None
    if c < MIN_PATTERN_SIDE or r < MIN_PATTERN_SIDE:
        raise ValueError(f"pattern {text!r}: at least {MIN_PATTERN_SIDE}x{MIN_PATTERN_SIDE} "
                         "inner corners")
    return c, r


def _pattern(a) -> tuple[int, int]:
    try:
        return check_pattern(a.pattern)
    except ValueError as err:
        raise ValueError(f"--{err}") from None


def rendered_board_views(cfg, pattern: tuple[int, int], square_m: float,
                         seed: int = 0) -> list[np.ndarray]:
    """Five simulator-rendered views of a checkerboard (centre and four tilted corners)."""
    from core.sim.camera import pixel_rays
    from core.sim.scene_objects import board_rotation, render_checkerboard

    poses = [((320, 240), 0.8, (0, 0, 0)), ((190, 150), 0.8, (25, -20, 10)),
             ((450, 330), 0.8, (-25, 20, -10)), ((450, 150), 0.85, (15, 25, 0)),
             ((190, 330), 0.85, (-20, -25, 20))]
    imgs = []
    for (col, row), depth, (tx, tz, rr) in poses:
        d = pixel_rays(np.array([col]), np.array([row]), cfg.camera)[0]
        imgs.append(render_checkerboard(cfg, d / d[1] * depth, board_rotation(tx, tz, rr),
                                        inner_corners=pattern, square_m=square_m,
                                        supersample=2, noise_sigma=2.0, seed=seed).image)
    return imgs


def _distortion(cfg, a):
    from core.calib.distortion import distortion_from_images

    pat = _pattern(a)
    imgs = ([_read_image(p) for p in a.images] if a.images
            else rendered_board_views(cfg, pat, a.square, a.seed))
    return distortion_from_images(imgs, pat, a.square, cfg.calibration.image_distance_px)


def _optical_axis(cfg, a):
    from core.calib.optical_axis import optical_axis_from_marker_images
    from core.sim.scene_objects import render_markers

    if a.before and a.after:
        b, f = _read_image(a.before), _read_image(a.after)
    else:
        lens0 = np.array([0.0, 0.0, 0.32])
        xs, zs = np.meshgrid([-0.5, -0.2, 0.2, 0.5], [-0.35, 0.0, 0.35])
        mk = np.stack([xs.ravel(), np.full(xs.size, 2.5), lens0[2] + zs.ravel()], 1)
        b, _ = render_markers(cfg, mk, lens0, noise_sigma=2.0, seed=a.seed)
        f, _ = render_markers(cfg, mk, lens0 + np.array([0, 0.4, 0]), noise_sigma=2.0,
                              seed=a.seed + 1)
    cal = cfg.calibration
    return optical_axis_from_marker_images(b, f, cal.image_distance_px, cal.kappa)


def _table_height(cfg, a):
    from core.calib.table_height import table_height, tracks_from_csv
    from core.sim.launcher import Launcher

    if a.tracks:
        tracks = tracks_from_csv(a.tracks)
    else:
        rng = np.random.default_rng(a.seed)
        step = max(1, round(cfg.sim.launcher.sample_rate_hz / cfg.camera.rate_hz))
        tracks = [(tr.t_s[::step], tr.xyz_m[::step, 2] + rng.normal(0, 0.003,
                                                                    tr.t_s[::step].shape))
                  for tr in Launcher(cfg, seed=a.seed).tracks(12)]
    return table_height(tracks, cfg.ball.radius_m)


def _delay(cfg, a):
    """The same figure as the page's delay procedure (``core.calib.delay.delay_from_report``:
    the phase slope of H_camera / H_robot over the axes); before, the first axis's
    second-order fits, which the rod resonance pulls (148 ms against 142 on one report)."""
    from core.calib.delay import delay_from_report

    if not a.report:
        raise ValueError("delay: give --report DIR/report.json from `pongbot identify` "
                         "(the simulated identification measures it)")
    try:
        rep = json_text.loads(Path(a.report).read_text(encoding="utf-8"))
    except ValueError as err:  # bad JSON, not UTF-8, too deep, an endless integer
        raise ValueError(f"{a.report}: not valid JSON ({err})") from None
    try:
        return delay_from_report(rep)
    except ValueError as err:
        raise ValueError(f"{a.report}: {err}") from None


def _colour(cfg, a):
    from core.calib.colour import pixels_at, train_colour
    from core.sim.camera import CameraRenderer

    if a.image:
        img = _read_image(a.image)
        ball, bg = _pairs(a.ball, "--ball"), _pairs(a.background, "--background")
    else:
        img, truth = CameraRenderer(cfg, a.seed).render(np.array([0.0, 1.0, 0.3]),
                                                        np.array([0.0, 0.0, 0.32]), 0.0)
        c, r = truth.centre_px
        ball = np.array([(c, r), (c - 4, r), (c + 4, r), (c, r - 4), (c, r + 4)])
        g = np.random.default_rng(a.seed).uniform([0, 0], [639, 479], (80, 2))
        bg = g[np.hypot(g[:, 0] - c, g[:, 1] - r) > 40]
    res, lut = train_colour(pixels_at(img, ball), pixels_at(img, bg))
    if res.accepted and a.out:
        res.details["written_to"] = str(lut.save(a.out))
    return res


def _offset(cfg, a):
    from core.calib.paddle_offset import SURVEY_POSES_M, paddle_offset
    from core.pose.monocular import PoseEstimator
    from core.sim.camera import CameraRenderer
    from core.vision.blobs import find_blobs
    from core.vision.classify import HsvThreshold
    from core.vision.features import blob_features

    ball = np.array([0.05, 1.1, 0.30])
    off = np.array(cfg.camera.lens_offset_m)  # the simulator's physical camera
    poses = np.array(SURVEY_POSES_M)
    cfg.sim.camera.occlusion_rate = 0.0
    cfg.sim.camera.distractor_rate = 0.0
    ren, pose, cls = CameraRenderer(cfg, a.seed), PoseEstimator(cfg), HsvThreshold()
    meas = []
    for i, p in enumerate(poses):
        img, _ = ren.render(ball, p + off, i * cfg.camera.frame_period_s)
        blobs = find_blobs(cls.classify(img))
        meas.append(pose.estimate(blob_features(blobs[0]), 0.0).xyz_camera if blobs
                    else np.full(3, np.nan))
    return paddle_offset(ball, poses, np.array(meas),
                         image_distance_px=cfg.calibration.image_distance_px,
                         ball_radius_m=cfg.ball.radius_m)


def _table_bounce(cfg, a):
    """The simulated rig's session: ``--shots`` launcher shots played in ekf mode through
    the full chain (``core.eval.play_session``), then the table from the EKF's rebounds."""
    from core.calib.result import CalibrationError
    from core.calib.table_bounce import table_bounce_from_rebounds
    from core.eval import play_session
    from core.predict.bounce_learning import table_priors
    from core.sim.launcher import Launcher

    if not 1 <= a.shots <= 5000:
        raise CalibrationError(f"--shots must be 1..5000, got {a.shots}")
    learning = play_session(cfg, Launcher(cfg, seed=a.seed).tracks(a.shots), a.seed)
    return table_bounce_from_rebounds(learning.summary(), table_priors(cfg))


def _sim_sweep(cfg, a) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The simulated rig's marker sweep (``core.calib.marker_sweep``) on a simulated-time
    runtime: (fixes, reports, sightings)."""
    from core.calib.marker_sweep import sweep_from_result
    from core.calib.result import CalibrationError
    from core.runtime import RigRuntime
    from core.sim.world import World
    from core.telemetry import ExperimentRecord, StartMarkerSweep

    if not 5 <= a.duration <= 120:
        raise CalibrationError(f"--duration must be 5..120 s, got {a.duration:g}")
    rt = RigRuntime(cfg, realtime=False, seed=a.seed, world=World(cfg, gap_s=0.0))
    rt.start()
    try:
        rt.advance(1.0)
        rt.handle(StartMarkerSweep(run_id=1, duration_s=a.duration))
        recs = rt.advance(rt.clock.now() + a.duration + 1.0)
    finally:
        rt.stop()
    ends = [r for r in recs if isinstance(r, ExperimentRecord) and r.state != "running"]
    if not ends or ends[-1].recording is None:
        why = (f"{ends[-1].state}: {ends[-1].error}" if ends else "did not end")
        raise CalibrationError(f"the marker sweep {why}")
    return sweep_from_result(ends[-1].recording, with_sightings=True)


def _delay_markers(cfg, a):
    """The delay from the markers' lens fixes in the simulated sweep
    (``core.calib.delay.delay_from_markers``)."""
    from core.calib.delay import delay_from_markers

    fixes, reports, _ = _sim_sweep(cfg, a)
    return delay_from_markers(fixes, reports, cfg)


def _reference_survey(cfg, a):
    """The markers' places (and the delay) from their sightings in the simulated sweep
    (``core.calib.reference_survey``)."""
    from core.calib.reference_survey import survey_markers

    _, reports, sights = _sim_sweep(cfg, a)
    return survey_markers(sights, reports, cfg)


RUNNERS = {"image-distance": _image_distance, "distortion": _distortion,
           "optical-axis": _optical_axis, "table-height": _table_height, "delay": _delay,
           "delay-markers": _delay_markers, "reference-survey": _reference_survey,
           "colour": _colour, "offset": _offset,
           "table-bounce": _table_bounce}


def default_args(procedure: str, **overrides) -> argparse.Namespace:
    """The CLI's defaults for ``procedure`` as a namespace (used by the REST endpoints)."""
    p = argparse.ArgumentParser()
    add_arguments(p)
    ns = p.parse_args([procedure])
    for k, v in overrides.items():
        setattr(ns, k, v)
    return ns


#: what each procedure needs from a rig with real hardware (without it, it renders the
#: simulator's data, which would calibrate the simulator)
REAL_INPUTS = {"image-distance": ("image",), "distortion": ("images",),
               "optical-axis": ("before", "after"), "table-height": ("tracks",),
               "delay": ("report",), "colour": ("image",)}
#: the procedures with no real-data path here: (what they simulate, what to do instead)
SIM_ONLY = {
    "offset": ("it renders the ball and the robot poses",
               "on real hardware measure the value and give it in [calibration] or POST it "
               "to /api/calibration"),
    "delay-markers": ("it sweeps the simulated robot",
                      "on real hardware the serving appliance sweeps the robot with the "
                      "markers in view: POST /api/procedures/delay-markers"),
    "reference-survey": ("it sweeps the simulated robot",
                         "on real hardware the serving appliance sweeps the robot with the "
                         "markers in view: POST /api/procedures/reference-survey"),
    "table-bounce": ("it plays simulated shots",
                     "on real hardware the serving appliance learns the table from the balls "
                     "it plays in ekf mode: store it from the page (POST "
                     "/api/procedures/table-bounce with save)"),
}


#: the data flags, and the procedures that read them (any other ignores them): the real
#: inputs above, and the colour procedure's clicks on its image and its table's file
DATA_FLAGS = {flag: tuple(p for p, flags in REAL_INPUTS.items() if flag in flags)
              for flags in REAL_INPUTS.values() for flag in flags} | {
              "ball": ("colour",), "background": ("colour",), "out": ("colour",)}


def check_given_inputs(args: argparse.Namespace) -> None:
    """ValueError for data given that the procedure would not read (it would calibrate from
    its rendered data and say nothing of them): a flag of another procedure, one of
    --before / --after alone, clicks without the --image they are on."""
    given = [k for k in DATA_FLAGS if getattr(args, k, None)]
    stray = [f"--{k}" for k in given if args.procedure not in DATA_FLAGS[k]]
    if stray:
        raise ValueError(f"{args.procedure}: {' and '.join(stray)} do(es) not go with this "
                         "procedure")
    if args.procedure == "optical-axis" and bool(args.before) != bool(args.after):
        raise ValueError("optical-axis: give --before and --after together (the images "
                         "before and after the forward move)")
    if args.procedure == "colour" and (args.ball or args.background) and not args.image:
        raise ValueError("colour: --ball / --background are clicks on --image: give it")
    if args.procedure == "colour" and args.image and not (args.ball and args.background):
        raise ValueError("colour: --image needs --ball and --background clicks on it")


def check_real_inputs(cfg, args: argparse.Namespace) -> None:
    """ValueError when ``cfg`` drives real hardware and the procedure would fall back to
    the simulator's rendered data."""
    if cfg.simulated:
        return
    if args.procedure in SIM_ONLY:
        what, instead = SIM_ONLY[args.procedure]
        raise ValueError(f"{args.procedure}: works on the simulated rig only ({what}); "
                         f"{instead}")
    need = REAL_INPUTS[args.procedure]
    missing = [f"--{n}" for n in need if not getattr(args, n)]
    if missing:
        raise ValueError(
            f"{args.procedure}: this rig drives real hardware (camera "
            f"{cfg.camera.source.type!r}, CAN {cfg.can.interface!r}): give "
            f"{' and '.join(missing)} captured on it; without them the procedure renders the "
            "simulator's data and would calibrate the simulator")


def run_procedure(cfg, args: argparse.Namespace):
    """Run one procedure; a CalibrationError becomes a refused result with the reason."""
    from core.calib.result import refuse_on_error

    check_given_inputs(args)
    check_real_inputs(cfg, args)
    if getattr(args, "save", None) and args.procedure in NOT_STORABLE:
        raise ValueError(f"--save: {args.procedure}'s result is not a calibration field "
                         f"({NOT_STORABLE[args.procedure]}); leave out --save")
    return refuse_on_error(args.procedure, lambda: RUNNERS[args.procedure](cfg, args))


def run(args: argparse.Namespace) -> int:
    from core.config import load_config

    cfg = load_config(args.config)
    res = run_procedure(cfg, args)
    if args.json:
        print(json.dumps(res.as_dict(), default=float))
    else:
        print(res.summary())
        for k, v in res.details.items():
            print(f"  {k}: {v}")
    if res.accepted and args.save:  # (a procedure without a storable result refused --save)
        from app.calib_store import CalibrationStore

        store = CalibrationStore(Path(args.save), cfg.calibration)
        cal = store.active().model_copy(update={res.parameter: res.value})
        saved = store.save(cal, note=f"pongbot calibrate {args.procedure}")
        print(f"saved as calibration version {saved.version}")
    return 0 if res.accepted else 3
