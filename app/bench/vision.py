"""``pongbot bench vision [--quick]``: speed against OpenCV baselines, and accuracy on
rendered rallies.

Speed: a fixed set of 640x480 frames rendered by the simulator (launcher shots, lens at
home, all camera effects on) is timed, in the same run, through
  * ours, full frame: classification -> blobs -> features -> tracer -> pose, every frame
    searched from scratch (ROI off);
  * ours, ROI: the same frames in sequence with the ROI on (frames where the ROI was used);
  * baselines: cv2.SimpleBlobDetector (defaults + bright-blob/area filters) and
    cv2.HoughCircles on the grey image, and the practical floor cv2.inRange +
    cv2.findContours. Medians, p99 and ratios ours / baseline are printed.

Accuracy: ``n`` rallies (300; --quick: 40), each a launcher shot seen by the camera at
the home position, with noise, blur, flicker, occlusions and distractors on (distractor
rate raised to at least ``DISTRACTOR_RATE`` per second so that they actually appear);
then 60 (--quick: 10) more with the eye-in-hand camera swaying (``lens_motion``).
Per rally: how many images in which the ball is fully in view, unoccluded and large
enough for the seed's m00 criterion pass until the focus is first on the ball (4 = the
seed's minimum trace length; "within 4 images"); per frame:
focus on a distractor / off the ball; the 3-D error of the pose against the simulator's
truth, relative to the distance, with every correction combination (ablation).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from core.config import RigConfig
from core.frames import Frame
from core.pose.monocular import PoseEstimator
from core.sim.camera import CameraRenderer
from core.sim.launcher import Launcher
from core.vision.pipeline import VisionPipeline

#: The accuracy run raises the distractor rate to at least this (windows with one / all).
DISTRACTOR_RATE = 0.5
#: "Clearly in view": true area at least this times the seed's m00 minimum (second metric)
VIEW_MARGIN = 1.3
#: The rallies' lens position (home: paddle centre + lens offset), robot frame.
HOME_LENS = (0.0, 0.0, 0.12)
#: A rally ends when the ball is this close to the lens plane (m).
END_Y_M = 0.12

CORRECTIONS = ("pose_correct_off_axis", "pose_correct_sphere", "pose_correct_ccd_rotation")


@dataclass
class RenderedFrame:
    image: np.ndarray
    t_s: float
    xyz_camera: np.ndarray
    truth: object  # core.sim.camera.RenderTruth
    rally: int
    k: int


def bench_config(cfg: RigConfig) -> RigConfig:
    c = cfg.model_copy(deep=True)
    c.sim.camera.distractor_rate = max(c.sim.camera.distractor_rate, DISTRACTOR_RATE)
    return c


def lens_motion(kind: str, t: float, phase: float) -> tuple[np.ndarray, np.ndarray]:
    """Lens position and velocity (robot frame): "home" stays put; "sway" moves the eye-in-
    hand camera like a slow tracking loop would: X 0.15 m at 0.8 Hz, Z 0.08 m at 1.1 Hz
    (peak accelerations ~3.8 m/s^2, i.e. the ball's apparent fall varies by +-0.4 g)."""
    home = np.array(HOME_LENS, dtype=np.float64)
    if kind == "home":
        return home, np.zeros(3)
    if kind != "sway":
        raise ValueError(f"unknown camera motion {kind!r}")
    wx, wz = 2 * math.pi * 0.8, 2 * math.pi * 1.1
    pos = home + np.array([0.15 * math.sin(wx * t + phase), 0.0,
                           0.08 * math.sin(wz * t + 2 * phase)])
    vel = np.array([0.15 * wx * math.cos(wx * t + phase), 0.0,
                    0.08 * wz * math.cos(wz * t + 2 * phase)])
    return pos, vel


def rally_frames(cfg: RigConfig, n: int, seed: int = 0, motion: str = "home"):
    """Yield (rally index, list of RenderedFrame) for ``n`` launcher shots."""
    launcher = Launcher(cfg, seed)
    dt = cfg.camera.frame_period_s
    rng = np.random.default_rng(seed + 7)
    renderer = None
    for i, shot in enumerate(launcher.shots(n)):
        if renderer is None or i % 10 == 0:  # a new room/distractor layout every 10 rallies
            renderer = CameraRenderer(cfg, seed=seed * 1000 + i)
        traj = launcher.trajectory(shot)
        t = float(traj.t_s[0]) + rng.uniform(0, dt)
        phase = rng.uniform(0, 2 * math.pi)
        # the renderer's occlusion and distractor events follow the absolute time: each
        # rally is shot at its own time so that rallies sharing a room do not share them
        t_abs = rng.uniform(0.0, 60.0)
        frames = []
        k = 0
        while t <= float(traj.t_s[-1]):
            st = traj.state_at(t)
            lens, lens_vel = lens_motion(motion, t_abs + t, phase)
            rel = st.pos_m - lens
            if rel[1] < END_Y_M:
                break
            img, truth = renderer.render(st.pos_m, lens, t_abs + t, st.vel_mps, lens_vel)
            frames.append(RenderedFrame(img, t_abs + t, rel, truth, i, k))
            k += 1
            t += dt
        yield i, frames


def _radius_px(truth) -> float:
    return math.sqrt(max(truth.area_px, 1.0) / math.pi)


def on_ball(features, truth) -> bool:
    if truth.centre_px is None or not truth.visible:
        return False
    d = math.hypot(features.col_c - truth.centre_px[0], features.row_c - truth.centre_px[1])
    return d < max(4.0, 0.6 * _radius_px(truth))


def on_distractor(features, truth) -> bool:
    return any(math.hypot(features.col_c - c, features.row_c - r) < rad + 3
               for c, r, rad in truth.distractors_px)


def evaluate_rallies(cfg: RigConfig, n: int, seed: int = 0, motion: str = "home") -> dict:
    """Accuracy figures over ``n`` rendered rallies (see the module docstring)."""
    cfg = bench_config(cfg)
    min_m00 = cfg.tracer.min_m00_seed_px2 * cfg.calibration.seed_scale**2
    pipe = VisionPipeline(cfg)
    poses = {}
    for combo in range(2 ** len(CORRECTIONS)):
        c = cfg.model_copy(deep=True)
        for j, name in enumerate(CORRECTIONS):
            setattr(c.vision, name, bool(combo >> j & 1))
        poses[combo] = PoseEstimator(c)
    delays, n_frames, n_focus, n_distr, n_off, n_distr_present = [], 0, 0, 0, 0, 0
    errs = {combo: [] for combo in poses}
    err_noborder, err_border, err_border_raw = [], [], []
    never = 0
    delays_m: list[int] = []
    n_qualifying: list[int] = []  # per rally with the ball in view: its qualifying images
    for _i, frames in rally_frames(cfg, n, seed, motion):
        pipe.reset()
        k_full = k_focus = None
        n_seen = 0  # images with the ball fully in view, unoccluded, above the m00 minimum
        k_full_m = None  # the same with the ball's true area >= VIEW_MARGIN x that minimum
        n_seen_m = 0
        n_qual = 0
        for fr in frames:
            tr = fr.truth
            res = pipe.process(Frame(fr.image, fr.t_s, fr.k))
            n_frames += 1
            if tr.distractors_px:
                n_distr_present += 1
            qualifies = (tr.fully_in_view and tr.occluded_fraction == 0
                         and tr.area_px > min_m00)
            if k_full is None and qualifies:
                k_full = fr.k
            n_qual += qualifies
            if k_full is not None and k_focus is None and qualifies:
                n_seen += 1
            clear = qualifies and tr.area_px > VIEW_MARGIN * min_m00
            if k_full_m is None and clear:
                k_full_m = fr.k
            if k_full_m is not None and k_focus is None and clear:
                n_seen_m += 1
            if res is None:
                continue
            n_focus += 1
            if on_distractor(res.raw_features, tr) and not on_ball(res.raw_features, tr):
                n_distr += 1
            if not on_ball(res.raw_features, tr):
                n_off += 1
                continue
            if k_focus is None:
                k_focus = fr.k
                n_seen += 0 if qualifies else 1  # the focus image itself counts
                n_seen_m += 0 if clear else 1
            dist = float(np.linalg.norm(fr.xyz_camera))
            for combo, pe in poses.items():
                m = pe.estimate(res.features, fr.t_s)
                errs[combo].append(float(np.linalg.norm(m.xyz_camera - fr.xyz_camera)) / dist)
            full = poses[2 ** len(CORRECTIONS) - 1]
            e = float(np.linalg.norm(full.estimate(res.features, fr.t_s).xyz_camera
                                     - fr.xyz_camera)) / dist
            if res.truncated:
                err_border.append(e)
                e_raw = float(np.linalg.norm(full.estimate(res.raw_features, fr.t_s).xyz_camera
                                             - fr.xyz_camera)) / dist
                err_border_raw.append(e_raw)
            else:
                err_noborder.append(e)
        if k_full is not None:
            if k_focus is None:
                never += 1
                delays.append(10**6)
            else:
                delays.append(n_seen)
            n_qualifying.append(n_qual)
        if k_full_m is not None:
            delays_m.append(10**6 if k_focus is None else
                            n_seen_m if k_focus >= k_full_m else 0)
    d = np.array(delays) if delays else np.zeros(0)
    # rallies whose ball qualifies in at least 4 images (the seed's minimum trace length):
    # a focus "within 4 images" is possible at all only for them
    seen4 = np.array(n_qualifying) >= 4 if delays else np.zeros(0, bool)
    dm = np.array(delays_m) if delays_m else np.zeros(0)
    all_on = 2 ** len(CORRECTIONS) - 1

    def stats(a: list[float]) -> dict:
        if not a:
            return {"n": 0}
        x = np.asarray(a)
        return {"n": len(x), "median": float(np.median(x)), "p95": float(np.percentile(x, 95)),
                "max": float(x.max())}

    out = {
        "rallies": n,
        "rallies_with_ball_in_view": len(delays),
        "frames": n_frames,
        "frames_with_focus": n_focus,
        "frames_with_distractor_in_view": n_distr_present,
        # delays: images (fully in view, unoccluded, m00 above the seed's minimum) from the
        # first such image up to and including the focus image; 4 = the seed's minimum
        "focus_within_4": float((d <= 4).mean()) if len(d) else float("nan"),
        "focus_within_5": float((d <= 5).mean()) if len(d) else float("nan"),
        "rallies_in_view_under_4": int((~seen4).sum()),
        "focus_within_4_of_seen4": float((d[seen4] <= 4).mean()) if seen4.any()
        else float("nan"),
        # the same counted from the first image where the ball's true area is VIEW_MARGIN
        # times the m00 minimum (a ball right at the threshold is missed half the time)
        "focus_within_4_margin": float((dm <= 4).mean()) if len(dm) else float("nan"),
        "focus_never": never,
        "focus_delay_median": float(np.median(d)) if len(d) else float("nan"),
        "distractor_focus_frame_rate": n_distr / max(n_frames, 1),
        "off_ball_focus_frame_rate": n_off / max(n_frames, 1),
        "pose_error_rel": stats(errs[all_on]),
        "pose_error_rel_seed": stats(errs[0]),
        "ablation": {
            "+".join(nm.removeprefix("pose_correct_") for j, nm in enumerate(CORRECTIONS)
                     if combo >> j & 1) or "seed": stats(v)
            for combo, v in errs.items()
        },
        "border_truncated": {"corrected": stats(err_border), "raw_m00": stats(err_border_raw)},
        "not_truncated": stats(err_noborder),
    }
    return out


# ------------------------------------------------------------------------ timing
class _Timer:
    """Wall-clock (perf_counter) and process CPU time (process_time, all threads) per call:
    on a shared, busy machine the wall-clock tail is mostly other processes; the CPU time
    is what the code itself costs."""

    def __init__(self) -> None:
        self.wall: list[float] = []
        self.cpu: list[float] = []

    def __call__(self, fn, *args):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn(*args)
        self.cpu.append(time.process_time() - c0)
        self.wall.append(time.perf_counter() - w0)
        return out

    def summary(self, reps: int = 1) -> dict:
        """Medians and p99 over every call; with ``reps`` > 1 (the same frames timed ``reps``
        times, in the same order) also the p99 over frames of each frame's best wall time
        across the repetitions (``p99_best_ms``): a frame slowed by another process in one
        repetition is not slow in all of them, while a frame that is costly to process is."""
        nan = float("nan")
        if not self.wall:
            return {"n": 0, "median_ms": nan, "p99_ms": nan, "cpu_median_ms": nan,
                    "cpu_p99_ms": nan, "p99_best_ms": nan}
        w, c = np.array(self.wall) * 1e3, np.array(self.cpu) * 1e3
        best = w.reshape(reps, -1).min(axis=0) if reps > 1 and len(w) % reps == 0 else w
        return {"n": len(w), "median_ms": float(np.median(w)),
                "p99_ms": float(np.percentile(w, 99)), "cpu_median_ms": float(np.median(c)),
                "cpu_p99_ms": float(np.percentile(c, 99)),
                "p99_best_ms": float(np.percentile(best, 99)), "reps": reps}


def _sbd() -> cv2.SimpleBlobDetector:
    p = cv2.SimpleBlobDetector_Params()
    p.filterByColor = True
    p.blobColor = 255
    p.filterByArea = True
    p.minArea = 20
    p.maxArea = 50000
    return cv2.SimpleBlobDetector_create(p)


def time_pipelines(cfg: RigConfig, frames: list[RenderedFrame], reps: int) -> dict:
    """Per-frame timings (one OpenCV thread for every method) of ours and the baselines."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return _time_pipelines(cfg, frames, reps)
    finally:
        cv2.setNumThreads(threads)


def _time_pipelines(cfg: RigConfig, frames: list[RenderedFrame], reps: int) -> dict:
    c_full = cfg.model_copy(deep=True)
    c_full.vision.roi = False
    pose = PoseEstimator(cfg)

    def ours(pipe: VisionPipeline, fr: RenderedFrame):
        r = pipe.process(Frame(fr.image, fr.t_s, fr.k))
        if r is not None:
            pose.estimate(r.features, fr.t_s)
        return r

    def from_scratch(pipe: VisionPipeline, fr: RenderedFrame):
        pipe.reset()
        return ours(pipe, fr)

    timers = {k: _Timer() for k in ("ours_full_frame", "ours_full_frame_reset", "ours_roi",
                                    "simple_blob_detector", "hough_circles",
                                    "inrange_findcontours")}
    det = _sbd()
    lo, hi = np.array([0, 60, 120], np.uint8), np.array([90, 170, 255], np.uint8)

    def hough(im: np.ndarray):
        return cv2.HoughCircles(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), cv2.HOUGH_GRADIENT, 1.5,
                                30, param1=100, param2=30, minRadius=4, maxRadius=120)

    def floor(im: np.ndarray):
        return cv2.findContours(cv2.inRange(im, lo, hi), cv2.RETR_EXTERNAL,
                                cv2.CHAIN_APPROX_SIMPLE)

    for _ in range(reps):
        # full frame in sequence (the tracer's history, focus and pose included), ROI mode
        # in sequence (only frames where the ROI was used are kept), full frame from scratch
        for name, pipe in (("ours_full_frame", VisionPipeline(c_full)),
                           ("ours_roi", VisionPipeline(cfg))):
            last = -1
            for fr in frames:
                if fr.rally != last:
                    pipe.reset()
                    last = fr.rally
                if name == "ours_roi":
                    t = _Timer()
                    r = t(ours, pipe, fr)
                    if r is not None and r.roi_used:
                        timers[name].wall += t.wall
                        timers[name].cpu += t.cpu
                else:
                    timers[name](ours, pipe, fr)
        scratch = VisionPipeline(c_full)
        for fr in frames:
            timers["ours_full_frame_reset"](from_scratch, scratch, fr)
            timers["simple_blob_detector"](det.detect, fr.image)
            timers["hough_circles"](hough, fr.image)
            timers["inrange_findcontours"](floor, fr.image)
    out = {k: t.summary(reps) for k, t in timers.items()}
    sbd = out["simple_blob_detector"]["median_ms"]
    out["ratio_full_vs_sbd"] = out["ours_full_frame"]["median_ms"] / sbd
    out["ratio_roi_vs_sbd"] = out["ours_roi"]["median_ms"] / sbd
    out["ratio_full_vs_hough"] = out["ours_full_frame"]["median_ms"] / out["hough_circles"][
        "median_ms"]
    out["ratio_full_vs_floor"] = out["ours_full_frame"]["median_ms"] / out[
        "inrange_findcontours"]["median_ms"]
    return out


def run(cfg: RigConfig, quick: bool = False) -> dict:
    n_speed = 4 if quick else 12
    frames: list[RenderedFrame] = []
    for _i, fr in rally_frames(bench_config(cfg), n_speed, seed=123):
        frames.extend(fr)
    speed = time_pipelines(cfg, frames, reps=1 if quick else 3)
    print(f"speed: {len(frames)} frames 640x480 from {n_speed} rallies")
    print("  (wall clock; in brackets the process CPU time, one OpenCV thread each)")
    for k in ("ours_full_frame", "ours_full_frame_reset", "ours_roi", "simple_blob_detector",
              "hough_circles", "inrange_findcontours"):
        s = speed[k]
        print(f"  {k:24s} median {s['median_ms']:7.3f} ms [{s['cpu_median_ms']:6.3f}]"
              f"   p99 {s['p99_ms']:7.3f} ms [{s['cpu_p99_ms']:6.3f}]   (n={s['n']})")
    print(f"  ratio full/SimpleBlobDetector {speed['ratio_full_vs_sbd']:.3f} (target <= 0.5)")
    print(f"  ratio ROI/SimpleBlobDetector  {speed['ratio_roi_vs_sbd']:.3f} (target <= 0.1)")
    print(f"  ratio full/HoughCircles       {speed['ratio_full_vs_hough']:.3f}")
    print(f"  ratio full/inRange+findContours (floor) {speed['ratio_full_vs_floor']:.3f}")
    sf = speed["ours_full_frame"]
    print(f"  full-pipeline p99 {sf['p99_ms']:.3f} ms wall, {sf['cpu_p99_ms']:.3f} ms CPU,"
          f" {sf['p99_best_ms']:.3f} ms per-frame best of {sf['reps']} runs (target < 2 ms;"
          f" floor inRange+findContours p99 {speed['inrange_findcontours']['p99_ms']:.3f} ms"
          f" wall, best of {sf['reps']}:"
          f" {speed['inrange_findcontours']['p99_best_ms']:.3f} ms)")
    n = 40 if quick else 300
    t0 = time.perf_counter()
    acc = evaluate_rallies(cfg, n, seed=1)
    print(f"accuracy: {n} rallies, {acc['frames']} frames ({time.perf_counter() - t0:.0f} s),"
          f" distractor in view in {acc['frames_with_distractor_in_view']} frames")
    print(f"  focus within 4 images of full view: {100 * acc['focus_within_4']:.1f} %"
          f" (target >= 99 %); within 5: {100 * acc['focus_within_5']:.1f} %; within 4 of the"
          f" ball's area reaching {VIEW_MARGIN} x the m00 minimum:"
          f" {100 * acc['focus_within_4_margin']:.1f} %;"
          f" never: {acc['focus_never']}")
    print(f"  of the {acc['rallies_with_ball_in_view'] - acc['rallies_in_view_under_4']} rallies"
          f" whose ball qualifies in >= 4 images (a 4-image trace is possible;"
          f" {acc['rallies_in_view_under_4']} qualify in fewer): focus within 4 images"
          f" {100 * acc['focus_within_4_of_seen4']:.1f} %")
    print(f"  focus on a distractor: {100 * acc['distractor_focus_frame_rate']:.3f} % of frames"
          f" (target <= 0.5 %); off the ball: {100 * acc['off_ball_focus_frame_rate']:.3f} %")
    pe = acc["pose_error_rel"]
    print(f"  3-D error / distance: median {100 * pe['median']:.2f} % (target <= 2 %),"
          f" p95 {100 * pe['p95']:.2f} % (target <= 5 %), n={pe['n']}")
    for name, s in acc["ablation"].items():
        if s["n"]:
            print(f"    pose corrections {name:28s} median {100 * s['median']:.2f} %"
                  f"  p95 {100 * s['p95']:.2f} %")
    n_sway = 10 if quick else 60
    sway = evaluate_rallies(cfg, n_sway, seed=2, motion="sway")
    ps = sway["pose_error_rel"]
    print(f"  moving camera (sway, {n_sway} rallies): focus within 4 images"
          f" {100 * sway['focus_within_4']:.1f} % ({VIEW_MARGIN} x margin:"
          f" {100 * sway['focus_within_4_margin']:.1f} %), on a distractor"
          f" {100 * sway['distractor_focus_frame_rate']:.3f} % of frames, 3-D error median"
          f" {100 * ps['median']:.2f} % p95 {100 * ps['p95']:.2f} %")
    b = acc["border_truncated"]
    if b["corrected"]["n"]:
        print(f"    ball cut by the border (n={b['corrected']['n']}): circle fit median"
              f" {100 * b['corrected']['median']:.2f} % p95 {100 * b['corrected']['p95']:.2f} %"
              f"; raw m00 median {100 * b['raw_m00']['median']:.2f} %"
              f" p95 {100 * b['raw_m00']['p95']:.2f} %")
    return {"speed": speed, "accuracy": acc, "accuracy_moving_camera": sway}
