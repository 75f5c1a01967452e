"""Choosing a diverse subset of stereo views, and the views held out of the fit.

A view is one image pair with the board found in both cameras. Each view is described by
where the board is in each image, how large it looks and how tilted it is; these are binned
and views are kept greedily, each time the one that fills the most bins not yet covered
(ties: the one farthest from those kept), so a long video's near-identical frames do not
outweigh the poses that constrain distortion and focal length.
"""

from dataclasses import dataclass

import numpy as np

from stereo_mocap.core.calibration.board import BoardDetection, common_corners


@dataclass(frozen=True)
class ViewSelectionConfig:
    """How many views are kept and held out.

    Attributes:
        max_views: most views kept (fit + held out); the fit's cost grows with them.
        position_bins: bins per image axis for the board centre (in each camera).
        size_bins: bins of the board's apparent size (share of the image diagonal).
        tilt_bins: bins of the board's tilt (foreshortening of opposite edges).
        min_feature_distance: views closer than this in the feature space (each feature in
            [0, 1]) to a kept view are duplicates and never kept.
        holdout_share: share of the kept views held out of the fit, for the epipolar check.
        min_holdout_views: hold out at least this many when the fit keeps its minimum.
    """

    max_views: int = 40
    position_bins: int = 3
    size_bins: int = 3
    tilt_bins: int = 3
    min_feature_distance: float = 0.02
    holdout_share: float = 0.2
    min_holdout_views: int = 2


@dataclass(frozen=True)
class ViewSelection:
    """Which views were kept.

    Attributes:
        fit: indices of the views the calibration fits, in the order they were chosen.
        held_out: indices of the views only checked (epipolar error), never fitted.
        bins_covered: number of (feature, bin) cells the kept views cover.
        bins_total: number of such cells.
    """

    fit: tuple[int, ...]
    held_out: tuple[int, ...]
    bins_covered: int
    bins_total: int


def view_features(left: BoardDetection, right: BoardDetection,
                  image_size: tuple[int, int]) -> np.ndarray:
    """(6,) features in [0, 1]: left centre u, v; right centre u, v; size; tilt.

    Args:
        left: the board's corners in the left camera (only those common to both count).
        right: the board's corners in the right camera.
        image_size: (width, height) pixels.
    """
    _, left_px, right_px = common_corners(left, right)
    size = np.array(image_size, dtype=np.float64)
    diagonal = float(np.hypot(*size))
    features = []
    for points in (left_px, right_px):
        features.extend(np.clip(points.mean(axis=0) / size, 0.0, 1.0))
    extent = left_px.max(axis=0) - left_px.min(axis=0)
    features.append(min(1.0, float(np.hypot(*extent)) / diagonal))
    features.append(_tilt(left_px))
    return np.array(features)


def _tilt(points: np.ndarray) -> float:
    """Foreshortening in [0, 1]: 0 for a board facing the camera, from its covariance."""
    # A tilted board's corner cloud is squeezed along the tilt; the axis ratio of its
    # covariance, against the board's own aspect, is a pose-free proxy. The absolute scale
    # of the difference is what the bins need, not the angle.
    eigen = np.linalg.eigvalsh(np.cov(points.T))
    if eigen[1] <= 0:
        return 1.0
    return float(np.clip(1.0 - np.sqrt(max(eigen[0], 0.0) / eigen[1]), 0.0, 1.0))


def _bins(features: np.ndarray, config: ViewSelectionConfig) -> list[tuple[int, int]]:
    """The (group, bin) cells one view covers."""
    p, s, t = config.position_bins, config.size_bins, config.tilt_bins

    def index(value: float, count: int) -> int:
        return min(count - 1, int(value * count))

    return [(0, index(features[0], p) * p + index(features[1], p)),
            (1, index(features[2], p) * p + index(features[3], p)),
            (2, index(features[4], s)),
            (3, index(features[5], t))]


def select_views(features: np.ndarray, config: ViewSelectionConfig,
                 min_fit_views: int) -> ViewSelection:
    """Keep a diverse subset of the views and split it into fit and held-out views.

    Args:
        features: (V, 6) ``view_features`` of every view with the board in both cameras.
        config: the selection's limits.
        min_fit_views: the calibration's minimum number of fitted views; views are held
            out only when at least this many remain for the fit.

    Returns:
        The selection. The held-out views are the last ones chosen (the least new), so the
        fit keeps the views that cover the bins.
    """
    features = np.asarray(features, dtype=np.float64).reshape(-1, 6)
    cells = [_bins(row, config) for row in features]
    covered: set[tuple[int, int]] = set()
    kept: list[int] = []
    remaining = list(range(len(features)))
    while remaining and len(kept) < config.max_views:
        if kept:
            distance = np.linalg.norm(features[remaining][:, None] - features[kept][None],
                                      axis=2).min(axis=1)
        else:
            distance = np.full(len(remaining), np.inf)
        novelty = np.array([len(set(cells[i]) - covered) for i in remaining])
        candidates = np.flatnonzero(distance >= config.min_feature_distance)
        if candidates.size == 0:
            break
        best = candidates[np.lexsort((-distance[candidates], -novelty[candidates]))[0]]
        chosen = remaining.pop(int(best))
        kept.append(chosen)
        covered.update(cells[chosen])
    holdout = max(config.min_holdout_views, int(round(config.holdout_share * len(kept))))
    if len(kept) - holdout < min_fit_views or config.holdout_share <= 0:
        holdout = max(0, min(holdout, len(kept) - min_fit_views)) if config.holdout_share > 0 \
            else 0
    p = config.position_bins
    total = 2 * p * p + config.size_bins + config.tilt_bins
    fit = tuple(kept[:len(kept) - holdout])
    return ViewSelection(fit, tuple(kept[len(kept) - holdout:]), len(covered), total)
