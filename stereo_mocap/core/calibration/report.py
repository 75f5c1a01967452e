"""The calibration report: figures as Markdown, corner coverage and per-view error as PNGs.

PNGs are drawn with OpenCV (no plotting library): ``coverage.png`` shows each camera's image
area (left | right, at image resolution) with every fitted corner (green) and held-out corner
(orange) and the view-selection's 3 x 3 position bins; ``per_view_error.png`` has one pair
of bars per fitted view (left blue, right red), RMS reprojection in pixels.
"""

from pathlib import Path

import cv2
import numpy as np

from stereo_mocap.core.calibration.stereo_calibration import StereoCalibration
from stereo_mocap.core.geometry.camera import DISTORTION_NAMES

_FIT = (90, 210, 90)        # BGR
_HELD_OUT = (40, 150, 250)
_LEFT_BAR = (200, 120, 40)
_RIGHT_BAR = (60, 60, 220)
_TEXT = (230, 230, 230)
_GRID = (70, 70, 70)


def summary_rows(calibration: StereoCalibration) -> list[tuple[str, str]]:
    """(name, value) rows of the report's figures, in the report's order."""
    rig = calibration.rig
    views = calibration.views
    epipolar = calibration.held_out_epipolar_px
    if epipolar.size:
        held = (f'{np.median(epipolar):.3f} / {np.percentile(epipolar, 95):.3f} px '
                f'({len(calibration.selection.held_out)} views, {epipolar.size} corners)')
    else:
        held = 'none held out (too few views to spare)'
    rows = [
        ('board', calibration.board.describe()),
        ('image size', f'{views.image_size[0]} x {views.image_size[1]} px'),
        ('image pairs read', str(len(views.labels))),
        ('board found: left / right / both',
         f'{sum(d is not None for d in views.left)} / '
         f'{sum(d is not None for d in views.right)} / {len(views.both)}'),
        ('views kept: fitted / held out',
         f'{len(calibration.selection.fit)} / {len(calibration.selection.held_out)} '
         f'(selection bins covered {calibration.selection.bins_covered} of '
         f'{calibration.selection.bins_total})'),
        ('RMS reprojection, mono: left / right',
         f'{calibration.rms_left_mono:.3f} / {calibration.rms_right_mono:.3f} px'),
        ('RMS reprojection, stereo fit: left / right',
         f'{calibration.rms_left:.3f} / {calibration.rms_right:.3f} px'),
        ('RMS reprojection, stereo fit: both', f'{calibration.rms_stereo:.3f} px'),
        ('held-out epipolar error: median / p95', held),
        ('baseline B', f'{rig.baseline_m:.5f} m'),
    ]
    for camera in (rig.left, rig.right):
        k, d = camera.camera_matrix, camera.distortion
        rows.append((f'{camera.name}: fx, fy, cx, cy',
                     f'{k[0, 0]:.2f}, {k[1, 1]:.2f}, {k[0, 2]:.2f}, {k[1, 2]:.2f} px'))
        rows.append((f'{camera.name}: {camera.distortion_model} '
                     f'{", ".join(DISTORTION_NAMES[camera.distortion_model])}',
                     ', '.join(f'{value:.5f}' for value in d)))
    angle = np.degrees(np.arccos(np.clip((np.trace(rig.rotation) - 1) / 2, -1.0, 1.0)))
    rows.append(('rotation between the cameras', f'{angle:.3f} deg'))
    _, _, _, p2 = rig.rectification()
    rows.append(("right P Tx = -fx' * B", f'{p2[0, 3]:.4f} px m'))
    return rows


def write_report(directory, calibration: StereoCalibration, command: str = '') -> list[Path]:
    """Write ``report.md``, ``coverage.png`` and ``per_view_error.png`` into ``directory``.

    Args:
        directory: an existing folder (the YAMLs' folder).
        calibration: the result to describe.
        command: the command line that produced it, quoted in the report.

    Returns:
        The three paths written.
    """
    directory = Path(directory)
    lines = ['# Stereo calibration report', '']
    if command:
        lines += [f'Command: `{command}`', '']
    lines += ['| figure | value |', '|---|---|']
    lines += [f'| {name} | {value} |' for name, value in summary_rows(calibration)]
    lines += ['', 'Per fitted view (RMS reprojection, px):', '', '| view | left | right |',
              '|---|---|---|']
    labels = calibration.views.labels
    for index, errors in zip(calibration.fit_view_indices(), calibration.per_view_error,
                             strict=True):
        lines.append(f'| {labels[index]} | {errors[0]:.3f} | {errors[1]:.3f} |')
    held = [labels[i] for i in calibration.held_out_view_indices()]
    lines += ['', f'Held-out views: {", ".join(held) if held else "none"}', '']
    report = directory / 'report.md'
    report.write_text('\n'.join(lines), encoding='utf-8')
    coverage = directory / 'coverage.png'
    cv2.imwrite(str(coverage), coverage_image(calibration))
    per_view = directory / 'per_view_error.png'
    cv2.imwrite(str(per_view), per_view_error_image(calibration))
    return [report, coverage, per_view]


def coverage_image(calibration: StereoCalibration) -> np.ndarray:
    """(H, 2W, 3) BGR: fitted and held-out corners over each camera's image area."""
    width, height = calibration.views.image_size
    panels = []
    for side, detections in (('left', calibration.views.left),
                             ('right', calibration.views.right)):
        panel = np.full((height, width, 3), 25, np.uint8)
        for k in (1, 2):
            cv2.line(panel, (k * width // 3, 0), (k * width // 3, height - 1), _GRID, 1)
            cv2.line(panel, (0, k * height // 3), (width - 1, k * height // 3), _GRID, 1)
        for indices, colour in ((calibration.fit_view_indices(), _FIT),
                                (calibration.held_out_view_indices(), _HELD_OUT)):
            for index in indices:
                for u, v in detections[index].image_points:
                    cv2.circle(panel, (int(round(u)), int(round(v))), 2, colour, -1,
                               cv2.LINE_AA)
        cv2.rectangle(panel, (0, 0), (width - 1, height - 1), _TEXT, 1)
        cv2.putText(panel, f'{side}: green fitted, orange held out', (8, 20),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, _TEXT, 1, cv2.LINE_AA)
        panels.append(panel)
    return np.hstack(panels)


def per_view_error_image(calibration: StereoCalibration, height: int = 360) -> np.ndarray:
    """(height, W, 3) BGR bar chart: RMS reprojection per fitted view, left and right."""
    errors = calibration.per_view_error
    count = len(errors)
    bar, gap, margin_left, margin_bottom, margin_top = 8, 6, 60, 30, 30
    width = max(560, margin_left + count * (2 * bar + gap) + 20)   # room for the title
    image = np.full((height, width, 3), 25, np.uint8)
    top = max(float(errors.max()) if count else 0.0, 1e-3) * 1.1
    plot_h = height - margin_bottom - margin_top
    base = height - margin_bottom
    for k in range(5):
        value = top * k / 4
        y = int(round(base - plot_h * k / 4))
        cv2.line(image, (margin_left, y), (width - 10, y), _GRID, 1)
        cv2.putText(image, f'{value:.2f}', (5, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, _TEXT,
                    1, cv2.LINE_AA)
    for i, (left_error, right_error) in enumerate(errors):
        x = margin_left + gap + i * (2 * bar + gap)
        for offset, value, colour in ((0, left_error, _LEFT_BAR),
                                      (bar, right_error, _RIGHT_BAR)):
            y = int(round(base - plot_h * value / top))
            cv2.rectangle(image, (x + offset, y), (x + offset + bar - 1, base), colour, -1)
        if i % 5 == 0:
            cv2.putText(image, str(i), (x, base + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.4, _TEXT, 1,
                        cv2.LINE_AA)
    cv2.putText(image, 'RMS reprojection per fitted view, px (blue left, red right)',
                (margin_left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, _TEXT, 1, cv2.LINE_AA)
    return image
