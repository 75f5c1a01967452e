"""`make bench-pose2sim`: stereo reconstruction on real video, against Pose2Sim's 4-camera result.

Data: the Pose2Sim demo (``../shared/data/real/pose2sim_demo``, SOURCES.md section 1): four
calibrated 1088x1920 cameras filming one man for 100 frames, OpenPose BODY_25B keypoints per
camera and frame, and Pose2Sim's own triangulation from all four cameras (TRC), the
reference. The reference is not ground truth: it is built from the same keypoints, with twice
as many views.

For each of the 6 camera pairs, every method of ``METHODS`` turns the pair's keypoints of our
16 joints into world points; a joint-frame counts where the method gives a point and the
reference has one (14 joints: pelvis and chest have no keypoint). Per pair and method: the
median and 90th percentile of the 3D distance to the reference (cm) and the number of
joint-frames. The methods: OpenCV's DLT, the project's ``triangulate``, and the skeleton fit
(``core/skeleton/keypoint_fit``: the model's joints, and the same refined towards each
joint's keypoint rays). The skeleton fit is then held against the issue's target (median
<= 0.8x DLT's on every pair), with the measurements that explain a miss: how the reference
was made, how far any fixed skeleton stays from it, and how much of each pair's error is a
constant per-joint offset from per-view keypoint biases. The frame alignment (TRC frame k =
video frame k - 1) is checked by reprojection and by triangulation at neighbouring offsets.
Prints the tables and writes them, with the command and the commit, to
``benchmarks/results/pose2sim.md``.
"""

import argparse
import itertools
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stereo_mocap.core.body.skeleton import JOINT_NAMES
from stereo_mocap.core.geometry.triangulation import triangulate
from stereo_mocap.core.geometry.views import CalibratedView, stereo_rig
from stereo_mocap.core.io.openpose import read_openpose_folder
from stereo_mocap.core.io.pose2sim_calibration import read_pose2sim_calibration
from stereo_mocap.core.io.trc import POSE2SIM_TRC_FRAME_OFFSET, pose2sim_trc_joints, read_trc
from stereo_mocap.core.skeleton.keypoint_fit import KeypointFit, KeypointSequenceFitter
from stereo_mocap.core.skeleton.keypoint_skeleton import triangulate_keypoints

REPO_ROOT = Path(__file__).resolve().parents[2]
DATA_DIR = REPO_ROOT.parent / 'shared' / 'data' / 'real' / 'pose2sim_demo'
CALIBRATION = 'Calib_qualisys.toml'
REFERENCE_TRC = Path('pose-3d') / 'S00_P00_T01_BalancingTrial_0-100.trc'
# A keypoint is used by the triangulation methods only above this confidence, in both views
# (the threshold SOURCES.md's check and the issue used).
MIN_CONFIDENCE = 0.5
# TRC-minus-video frame offsets tried by the alignment check, around Pose2Sim's convention.
CHECKED_OFFSETS = (0, 1, 2)
# The target: the skeleton fit's median at most this share of OpenCV DLT's, per pair.
TARGET_RATIO = 0.8
# Pose2Sim's triangulation (the reference) keeps keypoints above this confidence.
POSE2SIM_MIN_CONFIDENCE = 0.3


@dataclass(frozen=True)
class Pose2SimDemo:
    """The demo's cameras, their keypoints of our joints, and the aligned reference.

    Attributes:
        views: the V calibrated cameras, world frame Z up, metres.
        pixels: (V, F, 16, 2) raw pixels of our joints (``JOINT_NAMES`` order); NaN where a
            view has no keypoint (always for pelvis and chest).
        confidences: (V, F, 16) OpenPose confidences in [0, 1]; 0 where no keypoint.
        video_frames: (F,) int, the video frame number of each row.
        reference: (F, 16, 3) Pose2Sim's triangulation, metres, world frame, for the same
            video frames; NaN where it has no point (pelvis, chest, frames outside the TRC).
    """

    views: tuple[CalibratedView, ...]
    pixels: np.ndarray
    confidences: np.ndarray
    video_frames: np.ndarray
    reference: np.ndarray


def _camera_folder(view: CalibratedView) -> str:
    # The calibration names its cameras cam_01..cam_04, the keypoint folders cam01_json..
    return view.name.replace('_', '') + '_json'


def load_demo(data_dir: Path = DATA_DIR,
              trc_offset: int = POSE2SIM_TRC_FRAME_OFFSET) -> Pose2SimDemo:
    """Read the demo: calibration, OpenPose keypoints of every camera, and the TRC reference.

    Args:
        data_dir: the ``pose2sim_demo`` folder.
        trc_offset: TRC frame number minus video frame number (Pose2Sim: 1); other values
            deliberately misalign the reference, for the alignment check.

    Raises:
        CalibrationError, PoseDataError: a file is missing or malformed.
        ValueError: the cameras' keypoint files cover different frames.
    """
    data_dir = Path(data_dir)
    views = tuple(read_pose2sim_calibration(data_dir / CALIBRATION))
    sequences = [read_openpose_folder(data_dir / 'pose-2d-openpose' / _camera_folder(view))
                 for view in views]
    frames = sequences[0].frame_numbers
    for view, sequence in zip(views, sequences, strict=True):
        if not np.array_equal(sequence.frame_numbers, frames):
            raise ValueError(f'{view.name}: its keypoint files cover other frames than '
                             f'{views[0].name}\'s')
    joints = [sequence.joints() for sequence in sequences]
    trc = read_trc(data_dir / REFERENCE_TRC)
    by_frame = dict(zip(trc.frame_numbers.tolist(), pose2sim_trc_joints(trc), strict=True))
    missing = np.full(joints[0][0].shape[1:2] + (3,), np.nan)
    reference = np.stack([by_frame.get(int(f) + trc_offset, missing) for f in frames])
    return Pose2SimDemo(views, np.stack([p for p, _ in joints]),
                        np.stack([c for _, c in joints]), frames.copy(), reference)


# A reconstruction method for one camera pair: (views, pixels, confidences) -> world points.
#   views: the 2 CalibratedViews; pixels: (2, F, 16, 2) raw pixels, pixels[v] seen by views[v];
#   confidences: (2, F, 16) in [0, 1], 0 = no keypoint.
#   Returns (F, 16, 3) metres, world frame, NaN where the method gives no point.
PairMethod = Callable[[Sequence[CalibratedView], np.ndarray, np.ndarray], np.ndarray]


def _confident_pairs(pixels: np.ndarray, confidences: np.ndarray) -> np.ndarray:
    """(F, 16) bool: the joint has a keypoint above MIN_CONFIDENCE in both views."""
    finite = np.all(np.isfinite(pixels), axis=-1)
    return np.all(finite & (confidences > MIN_CONFIDENCE), axis=0)


def triangulate_opencv_dlt(views: Sequence[CalibratedView], pixels: np.ndarray,
                           confidences: np.ndarray) -> np.ndarray:
    """OpenCV's linear triangulation (``cv2.triangulatePoints``) of undistorted keypoints.

    Each view's pixels are undistorted to normalised coordinates (``cv2.undistortPoints``),
    so the projection matrices are the extrinsics ``[R | t]`` alone.
    """
    use = _confident_pairs(pixels, confidences)
    out = np.full(use.shape + (3,), np.nan)
    if not np.any(use):
        return out
    normalised = [cv2.undistortPoints(pixels[v][use].reshape(-1, 1, 2),
                                      view.camera.camera_matrix,
                                      view.camera.distortion).reshape(-1, 2)
                  for v, view in enumerate(views)]
    projections = [np.hstack([view.rotation, view.translation[:, None]]) for view in views]
    homogeneous = cv2.triangulatePoints(projections[0], projections[1],
                                        normalised[0].T, normalised[1].T)
    out[use] = (homogeneous[:3] / homogeneous[3]).T
    return out


def triangulate_stereo_mocap(views: Sequence[CalibratedView], pixels: np.ndarray,
                             confidences: np.ndarray) -> np.ndarray:
    """The project's ``triangulate`` (optimal correction, then DLT) on the pair's StereoRig.

    The first view is the rig's left camera; points come back in its optical frame and are
    moved to the world with ``world_from_left``. Points behind a camera are NaN.
    """
    use = _confident_pairs(pixels, confidences)
    out = np.full(use.shape + (3,), np.nan)
    if not np.any(use):
        return out
    placed = stereo_rig(views[0], views[1])
    result = triangulate(placed.rig, pixels[0][use], pixels[1][use])
    out[use] = placed.left_to_world(result.points)
    return out


class SkeletonFits:
    """``core/skeleton/keypoint_fit`` on a camera pair, run once for both of its outputs.

    The last pair's fit is kept, so the two METHODS entries (the model's joints and the
    refined points) share one fit; ``seconds_per_frame`` records each fitted pair's time.
    """

    def __init__(self):
        self._key = None
        self._fit: KeypointFit | None = None
        self.seconds_per_frame: dict[tuple[str, ...], float] = {}

    def result(self, views: Sequence[CalibratedView], pixels: np.ndarray,
               confidences: np.ndarray) -> KeypointFit:
        """The fit of these keypoints (cached for the last inputs)."""
        key = (tuple(view.name for view in views), pixels.tobytes(), confidences.tobytes())
        if key != self._key:
            self._fit = KeypointSequenceFitter(views).fit(pixels, confidences)
            self._key = key
            self.seconds_per_frame[key[0]] = self._fit.seconds_per_frame
        return self._fit

    def model_joints(self, views, pixels, confidences) -> np.ndarray:
        """PairMethod: the fitted model's joints that had a keypoint in either view."""
        return self.result(views, pixels, confidences).measured_joints(refined=False)

    def refined_joints(self, views, pixels, confidences) -> np.ndarray:
        """PairMethod: the refined points (keypoint rays with the model's joint as prior)."""
        return self.result(views, pixels, confidences).measured_joints(refined=True)


SKELETON_FITS = SkeletonFits()
SKELETON_FIT = 'skeleton fit'
SKELETON_FIT_REFINED = 'skeleton fit, refined'

# The compared methods, in table order. The skeleton fit uses keypoints down to confidence
# 0.3 and joints seen in one view, so its count column shows how many joint-frames it fills.
METHODS: dict[str, PairMethod] = {
    'OpenCV DLT': triangulate_opencv_dlt,
    'stereo_mocap triangulate': triangulate_stereo_mocap,
    SKELETON_FIT: SKELETON_FITS.model_joints,
    SKELETON_FIT_REFINED: SKELETON_FITS.refined_joints,
}


@dataclass(frozen=True)
class ErrorStats:
    """3D error over the joint-frames where both the estimate and the reference exist.

    Attributes:
        median_cm, p90_cm: median and 90th percentile of the distance, centimetres (NaN if
            no joint-frame).
        count: joint-frames compared.
    """

    median_cm: float
    p90_cm: float
    count: int


def errors_cm(estimate: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(F, 16) distance (cm) between (F, 16, 3) estimate and reference; NaN where either is."""
    return 100.0 * np.linalg.norm(np.asarray(estimate) - reference, axis=-1)


def error_stats(errors: np.ndarray) -> ErrorStats:
    """Median, p90 and count of the finite entries of an error array (cm)."""
    finite = errors[np.isfinite(errors)]
    if finite.size == 0:
        return ErrorStats(float('nan'), float('nan'), 0)
    return ErrorStats(float(np.median(finite)), float(np.percentile(finite, 90)),
                      int(finite.size))


def camera_pairs(demo: Pose2SimDemo) -> list[tuple[int, int]]:
    """All (i, j), i < j, index pairs of the demo's views: 6 for four cameras."""
    return list(itertools.combinations(range(len(demo.views)), 2))


def pair_label(demo: Pose2SimDemo, pair: tuple[int, int]) -> str:
    """E.g. 'cam_01 + cam_04'."""
    return f'{demo.views[pair[0]].name} + {demo.views[pair[1]].name}'


def estimate_pair(demo: Pose2SimDemo, pair: tuple[int, int], method: PairMethod) -> np.ndarray:
    """(F, 16, 3) one method's world points from one camera pair's keypoints."""
    index = list(pair)
    return method([demo.views[i] for i in index], demo.pixels[index], demo.confidences[index])


def run_method(demo: Pose2SimDemo, pair: tuple[int, int], method: PairMethod) -> np.ndarray:
    """(F, 16) error (cm) of one method on one camera pair; NaN where not compared."""
    return errors_cm(estimate_pair(demo, pair, method), demo.reference)


def reprojection_medians_px(demo: Pose2SimDemo) -> list[float]:
    """Per view: median distance (px) from the projected reference to OpenPose's keypoints.

    Only keypoints above MIN_CONFIDENCE count. A wrong axis convention or frame offset shows
    as tens to hundreds of pixels; the right one leaves the detector's own scatter.
    """
    medians = []
    flat_reference = demo.reference.reshape(-1, 3)
    for v, view in enumerate(demo.views):
        projected = view.project(flat_reference).reshape(demo.reference.shape[:2] + (2,))
        distance = np.linalg.norm(projected - demo.pixels[v], axis=-1)
        keep = (demo.confidences[v] > MIN_CONFIDENCE) & np.isfinite(distance)
        medians.append(float(np.median(distance[keep])))
    return medians


def reprojection_bias_px(demo: Pose2SimDemo) -> list[tuple[float, float]]:
    """Per view: mean (u, v) of OpenPose keypoint minus projected reference, pixels.

    Keypoints above Pose2Sim's own threshold count. A view whose keypoints sit consistently
    off the reference (calibration, detector bias) shows as a mean far from zero.
    """
    out = []
    for v, view in enumerate(demo.views):
        projected = view.project(demo.reference.reshape(-1, 3)).reshape(demo.pixels.shape[1:])
        residual = (demo.pixels[v] - projected)[demo.confidences[v] > POSE2SIM_MIN_CONFIDENCE]
        mean = np.nanmean(residual, axis=0)
        out.append((float(mean[0]), float(mean[1])))
    return out


def weighted_dlt_all_views(demo: Pose2SimDemo) -> np.ndarray:
    """(F, 16, 3) DLT of all views, rows weighted by confidence (> 0.3): Pose2Sim's method."""
    use = demo.confidences > POSE2SIM_MIN_CONFIDENCE
    return triangulate_keypoints(demo.views, demo.pixels, use, demo.confidences)


def rigid_floor(demo: Pose2SimDemo) -> np.ndarray:
    """(F, 16) error (cm) of the skeleton fit on the reference's own noise-free projections.

    The fit runs on all views with the reference projected as keypoints (confidence 1), so
    its skeleton is calibrated on the reference itself: what remains is how far the
    reference is from any fixed skeleton of our model.
    """
    projected = np.stack([view.project(demo.reference.reshape(-1, 3)).reshape(
        demo.pixels.shape[1:]) for view in demo.views])
    confidences = np.all(np.isfinite(projected), axis=-1).astype(np.float64)
    fit = KeypointSequenceFitter(demo.views).fit(projected, confidences)
    return errors_cm(fit.measured_joints(), demo.reference)


def without_constant_offsets_cm(estimate: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(F, 16) error (cm) once each joint's mean error vector over the sequence is removed."""
    difference = np.asarray(estimate) - reference
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', RuntimeWarning)     # pelvis, chest: all NaN
        mean = np.nanmean(difference, axis=0, keepdims=True)
    return 100.0 * np.linalg.norm(difference - mean, axis=-1)


def depth_share_cm(demo: Pose2SimDemo, pair: tuple[int, int], estimate: np.ndarray
                   ) -> tuple[float, float]:
    """Median error (cm) along a pair's least determined direction, and across it.

    At each reference joint the two rays' information ``sum_v (I - u_v u_v^T) / d_v^2`` (u_v
    the unit direction to camera v, d_v its distance) has a weakest eigenvector: the
    direction the pair's depth ambiguity leaves open. Returns the median absolute error
    component along it, and the median norm of the rest.
    """
    points = demo.reference
    difference = np.asarray(estimate) - points
    keep = np.all(np.isfinite(difference), axis=-1)
    if not np.any(keep):
        return float('nan'), float('nan')
    x, d = points[keep], difference[keep]
    information = np.zeros((x.shape[0], 3, 3))
    for v in pair:
        ray = x - demo.views[v].centre
        distance = np.linalg.norm(ray, axis=1)
        u = ray / distance[:, None]
        information += (np.eye(3) - u[:, :, None] * u[:, None, :]) / distance[:, None, None] ** 2
    weakest = np.linalg.eigh(information)[1][:, :, 0]
    along = np.sum(d * weakest, axis=1)
    across = np.linalg.norm(d - along[:, None] * weakest, axis=1)
    return 100.0 * float(np.median(np.abs(along))), 100.0 * float(np.median(across))


def target_section(demo: Pose2SimDemo, estimates: dict[str, list[np.ndarray]],
                   seconds_per_frame: dict[tuple[str, ...], float]) -> list[str]:
    """The skeleton fit against the issue's target (median <= 0.8x DLT's), and why.

    Args:
        demo: the aligned demo.
        estimates: per method, the (F, 16, 3) estimates of each pair, ``camera_pairs`` order.
        seconds_per_frame: the fit's time per frame, by the pair's view names.
    """
    pairs = camera_pairs(demo)
    reference = demo.reference
    dlt = [errors_cm(e, reference) for e in estimates['OpenCV DLT']]
    fits = {name: [errors_cm(e, reference) for e in estimates[name]]
            for name in (SKELETON_FIT, SKELETON_FIT_REFINED)}
    lines = ['## Skeleton fit against the target', '',
             f'Target (issue 8): the skeleton fit\'s median at most {TARGET_RATIO}x OpenCV '
             'DLT\'s on every pair. Each skeleton column: median (cm) over all its joint-frames '
             'and, after "/", over DLT\'s joint-frames only; x = ratio to DLT\'s median. '
             'Skeleton fit = the fitted model\'s joints; refined = each joint\'s keypoint rays '
             'with the model\'s joint as a 4 cm prior (`keypoint_fit.refine_joints`).', '',
             '| pair | DLT median (cm) | target (cm) | skeleton fit (cm) | refined (cm) | '
             'target met | fit time (ms/frame) |',
             '|---|---|---|---|---|---|---|']
    met_pairs = 0
    best_ratio = []
    for k, pair in enumerate(pairs):
        base = error_stats(dlt[k]).median_cm
        cells, met = [], []
        for name in (SKELETON_FIT, SKELETON_FIT_REFINED):
            own = error_stats(fits[name][k]).median_cm
            same = error_stats(np.where(np.isfinite(dlt[k]), fits[name][k], np.nan)).median_cm
            cells.append(f'{own:.2f} (x{own / base:.2f}) / {same:.2f} (x{same / base:.2f})')
            met.append(own <= TARGET_RATIO * base)
            best_ratio.append(own / base)
        met_pairs += any(met)
        names = tuple(demo.views[i].name for i in pair)
        ms = 1000.0 * seconds_per_frame.get(names, float('nan'))
        lines.append(f'| {pair_label(demo, pair)} | {base:.2f} | {TARGET_RATIO * base:.2f} | '
                     + ' | '.join(cells) + f' | {"yes" if any(met) else "no"} | {ms:.0f} |')

    weighted = error_stats(errors_cm(weighted_dlt_all_views(demo), reference))
    floor = error_stats(rigid_floor(demo))
    bias = reprojection_bias_px(demo)
    constant = {name: [error_stats(without_constant_offsets_cm(e, reference)).median_cm
                       for e in estimates[name]]
                for name in ('OpenCV DLT', SKELETON_FIT, SKELETON_FIT_REFINED)}
    lines += ['', 'The same medians (cm) once each joint\'s constant error over the 100 frames '
              '(its mean error vector) is removed:', '',
              '| pair | OpenCV DLT | skeleton fit | refined |', '|---|---|---|---|']
    for k, pair in enumerate(pairs):
        lines.append(f'| {pair_label(demo, pair)} | ' + ' | '.join(
            f'{constant[name][k]:.2f}' for name in constant) + ' |')
    dlt_medians = [error_stats(e).median_cm for e in dlt]
    best_pair = int(np.argmin(dlt_medians))
    depth = [depth_share_cm(demo, pair, e) for pair, e in zip(pairs, estimates['OpenCV DLT'],
                                                               strict=True)]
    biased = sorted(range(len(bias)), key=lambda v: -np.hypot(*bias[v]))
    p90_better = sum(error_stats(f).p90_cm < error_stats(d).p90_cm
                     for f, d in zip(fits[SKELETON_FIT_REFINED], dlt, strict=True))
    counts = [error_stats(e).count for e in dlt]
    fit_counts = [error_stats(e).count for e in fits[SKELETON_FIT_REFINED]]

    def span(values, digits=0):
        low, high = f'{min(values):.{digits}f}', f'{max(values):.{digits}f}'
        return low if low == high else f'{low}-{high}'

    verdict = ('Met on every pair.' if met_pairs == len(pairs) else
               f'Met on {met_pairs} of {len(pairs)} pairs: the skeleton outputs\' medians are '
               f'{span(best_ratio, 2)}x DLT\'s. Measured why:')
    lines += ['', '### Why', '',
              f'- {verdict}',
              f'- The reference is Pose2Sim\'s DLT of all four views, rows weighted by '
              f'confidence (> {POSE2SIM_MIN_CONFIDENCE}): that triangulation reproduces it to '
              f'{weighted.median_cm:.3f} cm median (p90 {weighted.p90_cm:.1f} cm: the frames '
              'where Pose2Sim dropped a camera for its reprojection error). No body model: its '
              'bone lengths and torso shape change from frame to frame with the keypoints.',
              f'- A fixed skeleton cannot follow that. The same fit run on the reference\'s own '
              f'projections into all four cameras (noise-free keypoints, skeleton calibrated '
              f'on the reference) stays {floor.median_cm:.2f} cm median (p90 '
              f'{floor.p90_cm:.2f} cm) from it: the rigid-model floor, against a target of '
              f'{TARGET_RATIO * dlt_medians[best_pair]:.2f} cm on the best pair '
              f'({pair_label(demo, pairs[best_pair])}). The refined points are not bound by it '
              'where both views see the joint.',
              '- Much of a pair\'s error is a constant offset, not noise a model could average '
              'out: removing each joint\'s constant error over the sequence cuts '
              f'DLT\'s medians from {span(dlt_medians, 2)} to '
              f'{span(constant["OpenCV DLT"], 2)} cm. They '
              'come from per-view biases of the keypoints against the calibration: the '
              'reference reprojects onto the keypoints at a mean offset (u, v) of '
              + ', '.join(f'({bias[v][0]:+.0f}, {bias[v][1]:+.0f}) px in '
                          f'{demo.views[v].name}' for v in biased)
              + '. Two views meet where their biases put the rays, more along the pair\'s '
              'least determined direction than across it (its depth ambiguity: DLT\'s median '
              'error along it '
              f'is {span([a for a, _ in depth], 2)} cm, across it '
              f'{span([b for _, b in depth], 2)} cm); the reference averages them with two '
              'more views. Nothing in two views, '
              'a body model included (its skeleton is calibrated on the same pair), shows that '
              'offset, so the fit inherits it; without the constant offsets the refined points '
              'are at '
              f'{span(constant[SKELETON_FIT_REFINED], 2)} cm, DLT at '
              f'{span(constant["OpenCV DLT"], 2)}.',
              f'- What the fit adds: every joint with a keypoint in either view, '
              f'{span(fit_counts)} joint-frames a pair against DLT\'s {span(counts)} '
              '(confidence >= 0.3, joints seen in one view); a '
              f'lower p90 than DLT on {p90_better} of {len(pairs)} pairs (refined); one '
              'skeleton with fixed bone lengths and joint angles for the whole sequence.']
    return lines


def ray_angles_deg(demo: Pose2SimDemo, pair: tuple[int, int]) -> float:
    """Median angle (degrees) at the reference joints between the rays to the two cameras.

    Near 90 degrees depth is best conditioned; near 0 or 180 (cameras side by side, or facing
    each other across the person) an image error moves the point far along the rays.
    """
    points = demo.reference.reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    a = demo.views[pair[0]].centre - points
    b = demo.views[pair[1]].centre - points
    cos = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return float(np.degrees(np.median(np.arccos(np.clip(cos, -1.0, 1.0)))))


# The code this benchmark runs: uncommitted changes elsewhere in the tree do not affect it.
_MEASURED_PATHS = ('stereo_mocap/cli/bench_pose2sim.py', 'stereo_mocap/core/io',
                   'stereo_mocap/core/geometry', 'stereo_mocap/core/body/skeleton.py',
                   'stereo_mocap/core/body/joint_angles.py', 'stereo_mocap/core/body/rotations.py',
                   'stereo_mocap/core/skeleton/keypoint_fit.py',
                   'stereo_mocap/core/skeleton/fit.py', 'stereo_mocap/core/skeleton/kinematics.py',
                   'stereo_mocap/core/skeleton/motion.py', 'stereo_mocap/core/skeleton/person.py',
                   'stereo_mocap/core/states.py', 'stereo_mocap/core/errors.py')


def _commit() -> str:
    try:
        head = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=REPO_ROOT,
                              capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(['git', 'status', '--porcelain', '--', *_MEASURED_PATHS],
                               cwd=REPO_ROOT, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return 'unknown'
    return (head or 'unknown') + (' (with uncommitted changes)' if dirty.stdout else '')


def _cm(value: float) -> str:
    return '-' if not np.isfinite(value) else f'{value:.2f}'


@dataclass(frozen=True)
class OffsetCheck:
    """The reference compared at one TRC-minus-video frame offset.

    Attributes:
        offset: TRC ``Frame#`` minus the video frame it is compared with.
        reprojection_px: per view, ``reprojection_medians_px``.
        dlt_pooled_cm: OpenCV DLT median error over all pairs' joint-frames, cm.
        dlt_pair_cm: per pair (``camera_pairs`` order), OpenCV DLT median error, cm.
    """

    offset: int
    reprojection_px: list[float]
    dlt_pooled_cm: float
    dlt_pair_cm: list[float]


def check_offset(data_dir: Path, offset: int) -> OffsetCheck:
    """Reprojection and OpenCV DLT error with the reference shifted to ``offset``."""
    demo = load_demo(data_dir, trc_offset=offset)
    errors = [run_method(demo, pair, triangulate_opencv_dlt) for pair in camera_pairs(demo)]
    pooled = np.concatenate([e.ravel() for e in errors])
    return OffsetCheck(offset, reprojection_medians_px(demo), error_stats(pooled).median_cm,
                       [error_stats(e).median_cm for e in errors])


def alignment_section(data_dir: Path, demo: Pose2SimDemo) -> tuple[list[str], list[OffsetCheck]]:
    """The frame-offset check as markdown lines, and its numbers."""
    checks = [check_offset(data_dir, offset) for offset in CHECKED_OFFSETS]
    names = [view.name for view in demo.views]
    pairs = [pair_label(demo, pair) for pair in camera_pairs(demo)]
    lines = ['## Frame alignment', '',
             'Offset = TRC `Frame#` minus the video frame it is compared with (Pose2Sim\'s '
             'convention: 1). Reprojection: median distance (px) from the reference projected '
             'through the calibration to the OpenPose keypoints of our 14 joints (confidence '
             '> 0.5). DLT: median 3D error (cm) of OpenCV DLT, pooled over the 6 pairs and '
             'per pair.', '',
             '| offset | ' + ' | '.join(f'reprojection {n} (px)' for n in names)
             + ' | DLT, all pairs (cm) |',
             '|---|' + '---|' * (len(names) + 1)]
    for check in checks:
        mark = ' (Pose2Sim)' if check.offset == POSE2SIM_TRC_FRAME_OFFSET else ''
        lines.append(f'| {check.offset}{mark} | '
                     + ' | '.join(f'{m:.1f}' for m in check.reprojection_px)
                     + f' | {check.dlt_pooled_cm:.2f} |')
    lines += ['', '| offset | ' + ' | '.join(f'DLT {p} (cm)' for p in pairs) + ' |',
              '|---|' + '---|' * len(pairs)]
    for check in checks:
        lines.append(f'| {check.offset} | ' + ' | '.join(f'{m:.2f}' for m in check.dlt_pair_cm)
                     + ' |')
    return lines, checks


def reading(demo: Pose2SimDemo, checks: list[OffsetCheck],
            pair_errors: dict[str, list[np.ndarray]]) -> list[str]:
    """The 'Reading it' notes, with this run's numbers.

    Args:
        demo: the aligned demo.
        checks: ``alignment_section``'s offset checks.
        pair_errors: per method, the (F, 16) errors (cm) of each pair, ``camera_pairs`` order.
    """
    by_offset = {check.offset: check for check in checks}
    labels = [pair_label(demo, pair) for pair in camera_pairs(demo)]
    best = by_offset[POSE2SIM_TRC_FRAME_OFFSET]
    shifted = by_offset.get(POSE2SIM_TRC_FRAME_OFFSET + 1)
    lowest = min(checks, key=lambda c: c.dlt_pooled_cm)
    agreeing = [view.name for v, view in enumerate(demo.views)
                if best.reprojection_px[v] == min(c.reprojection_px[v] for c in checks)]
    verdict = ('TRC frame k is video frame k - 1, as SOURCES.md found'
               if lowest is best else 'NOT the offset Pose2Sim\'s convention gives: check it')
    lines = ['## Reading it', '',
             f'- Alignment: offset {lowest.offset} gives the lowest pooled DLT error '
             f'({lowest.dlt_pooled_cm:.2f} cm); offset {best.offset} the lowest reprojection '
             f'in {", ".join(agreeing) or "no view"}; {verdict}.']
    if shifted is not None and 'cam_01 + cam_04' in labels and 'cam_01 + cam_03' in labels:
        i14, i13 = labels.index('cam_01 + cam_04'), labels.index('cam_01 + cam_03')
        same_ranking = all(f(best.dlt_pair_cm) == f(shifted.dlt_pair_cm)
                           for f in (np.nanargmin, np.nanargmax))
        lines.append(
            f'- The issue quotes OpenCV DLT medians of 2.7 cm (cam_01 + cam_04) to 8.0 cm '
            f'(cam_01 + cam_03). Aligned, they are {best.dlt_pair_cm[i14]:.2f} and '
            f'{best.dlt_pair_cm[i13]:.2f} cm; one frame further (offset '
            f'{shifted.offset}: the TRC\'s 0-based row index read as its frame number) they '
            f'are {shifted.dlt_pair_cm[i14]:.2f} and {shifted.dlt_pair_cm[i13]:.2f} cm, the '
            f'quoted figures.'
            + (' Best and worst pair are the same either way.' if same_ranking else ''))
    pair_medians = [error_stats(e).median_cm for e in pair_errors['OpenCV DLT']]
    worst = int(np.nanargmax(pair_medians))
    views = camera_pairs(demo)[worst]
    order = np.argsort(best.reprojection_px)[::-1]
    lines.append(
        f'- The worst pair, {labels[worst]} ({pair_medians[worst]:.2f} cm), joins the views '
        f'whose reprojection distances rank '
        + ' and '.join(str(int(np.flatnonzero(order == v)[0]) + 1) for v in views)
        + f' of {len(demo.views)} (largest first; SOURCES.md finds cam_03 1-2 frames late '
        'against the others). The ray angle alone does not rank the pairs: cameras facing '
        'each other across the person (near 180 degrees) can still do well.')
    if {'OpenCV DLT', 'stereo_mocap triangulate'} <= set(pair_errors):
        change = max(abs(error_stats(a).median_cm - error_stats(b).median_cm)
                     for a, b in zip(pair_errors['OpenCV DLT'],
                                     pair_errors['stereo_mocap triangulate'], strict=True))
        lines.append(
            '- The project\'s triangulate differs from OpenCV DLT by the optimal correction '
            f'only; it moves a pair\'s median by {change:.2f} cm at most here.')
    return lines


def main(argv=None) -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(prog='bench-pose2sim', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--data', type=Path, default=DATA_DIR, help='the pose2sim_demo folder')
    parser.add_argument('--out', type=Path,
                        default=REPO_ROOT / 'benchmarks' / 'results' / 'pose2sim.md')
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if not args.data.is_dir():
        print(f'bench-pose2sim: {args.data} is missing (the shared Pose2Sim demo)',
              file=sys.stderr)
        return 2
    started = time.perf_counter()
    demo = load_demo(args.data)
    header = ('| pair | ray angle (deg) | '
              + ' | '.join(f'{name}: median / p90 (cm), n' for name in METHODS) + ' |')
    rows = [header, '|---|---|' + '---|' * len(METHODS)]
    per_joint = {name: [] for name in METHODS}
    estimates = {name: [] for name in METHODS}
    for pair in camera_pairs(demo):
        cells = []
        for name, method in METHODS.items():
            estimate = estimate_pair(demo, pair, method)
            errors = errors_cm(estimate, demo.reference)
            estimates[name].append(estimate)
            per_joint[name].append(errors)
            stats = error_stats(errors)
            cells.append(f'{_cm(stats.median_cm)} / {_cm(stats.p90_cm)}, {stats.count}')
        rows.append(f'| {pair_label(demo, pair)} | {ray_angles_deg(demo, pair):.0f} | '
                    + ' | '.join(cells) + ' |')
    print('\n'.join(rows), flush=True)
    joint_rows = ['| joint | ' + ' | '.join(f'{name}: median (cm), n' for name in METHODS)
                  + ' |', '|---|' + '---|' * len(METHODS)]
    for j, joint in enumerate(JOINT_NAMES):
        stats = {name: error_stats(np.concatenate([e[:, j] for e in errors]))
                 for name, errors in per_joint.items()}
        if all(s.count == 0 for s in stats.values()):
            continue
        joint_rows.append(f'| {joint} | ' + ' | '.join(
            f'{_cm(s.median_cm)}, {s.count}' for s in stats.values()) + ' |')
    alignment, checks = alignment_section(args.data, demo)
    print('\n' + '\n'.join(alignment), flush=True)
    target = []
    if {'OpenCV DLT', SKELETON_FIT, SKELETON_FIT_REFINED} <= set(METHODS):
        target = ['', *target_section(demo, estimates, SKELETON_FITS.seconds_per_frame)]
        print('\n'.join(target), flush=True)
    elapsed = time.perf_counter() - started
    text = '\n'.join([
        '# Pose2Sim demo: stereo pairs against the 4-camera reference',
        '',
        f'Command: `make bench-pose2sim`. Commit measured: {_commit()}. Run time: '
        f'{elapsed:.1f} s.',
        '',
        f'Data: `../shared/data/real/pose2sim_demo` (SOURCES.md section 1): '
        f'{len(demo.views)} calibrated cameras (1088x1920, world Z up, metres), '
        f'{demo.video_frames.size} video frames, OpenPose BODY_25B keypoints; reference = '
        'Pose2Sim\'s triangulation from all four cameras (`pose-3d/'
        'S00_P00_T01_BalancingTrial_0-100.trc`), built from the same keypoints: a '
        'reference, not ground truth. TRC frame k is compared with video frame k - 1 (checked '
        'below). Joints: our 14 with a keypoint (pelvis and chest have none).',
        '',
        'Triangulation methods use a joint-frame when its keypoint has confidence > 0.5 in '
        'both views, undistorted with the calibration. OpenCV DLT: `cv2.triangulatePoints` '
        'on normalised coordinates. stereo_mocap triangulate: '
        '`core/geometry/triangulation.triangulate` on the pair\'s `StereoRig` '
        '(Hartley-Sturm optimal correction, then DLT; first camera = left). Error: 3D '
        'distance to the reference; n = joint-frames compared. Ray angle: median angle at the '
        'reference joints between the directions to the two cameras (90 is best conditioned, '
        'near 180 the cameras face each other across the person).',
        '',
        'Skeleton fit: `core/skeleton/keypoint_fit.KeypointSequenceFitter` on the pair: the '
        'person\'s skeleton calibrated on the pair\'s own DLT of confident keypoints over the '
        'sequence (trimmed means), then per frame the robust fit of root pose and 21 joint '
        'angles to both views\' keypoints (confidence >= 0.3, weighted by confidence; a joint '
        'one view sees counts), from the previous frame\'s pose and the joint-angle solver\'s, '
        'with the previous pose as prior. It gives every joint with a keypoint in either view; '
        '"refined" moves each one to its keypoint rays with the model\'s joint as prior. '
        'Settings: `KeypointFitConfig()` defaults, the same for every pair.',
        '',
        '## Per camera pair',
        '',
        *rows,
        *target,
        '',
        '## Per joint, all pairs pooled',
        '',
        *joint_rows,
        '',
        *alignment,
        '',
        *reading(demo, checks, per_joint),
        '',
    ])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f'\nwritten to {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
