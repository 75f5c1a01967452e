"""Marker blob detection: bright round blobs to sub-pixel centroids.

A marker is a small bright disc on a darker, not necessarily uniform surround (the body's grey
capsules, the dark background, or both at a limb's edge). Detection runs in two steps:

1. Segmentation: threshold the image (a fixed grey level, or a margin above the local mean),
   label its 8-connected components (``cv2.connectedComponents``) and keep those whose pixel
   count and second-moment roundness fit a marker. The per-component sums come from
   ``np.bincount`` over the few foreground pixels: in OpenCV 5.1,
   ``connectedComponentsWithStats`` costs ~2 ms on 640 x 480, ten times the labelling.
2. Measurement: for each kept blob, estimate the surround's grey level in every direction from
   a ring just outside the blob, turn each pixel into a coverage fraction
   ``(I - background) / (peak - background)`` and take the coverage-weighted centroid inside a
   circular window. The per-direction background keeps the centroid unbiased when the blob
   sits on a body/background edge; the window is re-centred once on the first estimate so
   the noise it includes is symmetric about the blob.

All blobs are measured together on small fixed-size windows (numpy, no per-blob loop).

Frames: pixel coordinates of the input image, x to the right and y down, with the centre of
pixel (column u, row v) at (u, v); the same convention as the synthetic scene's ground truth
and ``cv2.calcOpticalFlowPyrLK``.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.tunables import tunable

THRESHOLD_MODES = ('fixed', 'local')
# Directions at which the surround is sampled around each blob: at a radius of ~7 px this is
# one sample per 1.4 px of circumference, as fine as the pixels it stands for.
_RING_SAMPLES = 32
# The innermost surround sample, px beyond the blob's equivalent radius: clear of the
# anti-aliased rim (half a pixel) with a pixel to spare.
_RING_START_PX = 1.0
# Second-moment variance of a single pixel (a unit square), px^2: keeps one-pixel-wide lines
# from having a zero minor axis.
_PIXEL_VARIANCE = 1.0 / 12.0


@dataclass(frozen=True)
class DetectorConfig:
    """How bright blobs are found and which of them count as markers.

    Attributes:
        threshold_mode: 'fixed' keeps pixels brighter than ``threshold``; 'local' keeps pixels
            brighter than their local mean (a ``local_window_px`` box) by ``local_contrast``,
            for uneven lighting. (Otsu's method is not offered: markers are well under 1 % of
            the pixels, so Otsu splits body from background, not markers from body.)
        threshold: grey level (0-255) for 'fixed'. The default 150 lies between the brightest
            body shading (80, plus 8.75 sigma of noise at sigma = 8) and a marker (255, still
            above 200 when blurred by 2 px), with room on both sides.
        local_contrast: grey levels above the local mean for 'local'.
        local_window_px: odd side of the local-mean box for 'local', pixels; it must be much
            larger than a marker so the marker barely raises its own local mean.
        min_area_px: fewest thresholded pixels of a marker (rejects noise specks); a 2.5 cm
            marker at 5 m with f = 500 px covers about 20 px.
        max_area_px: most thresholded pixels of a marker (rejects lamps, reflections); a
            2.5 cm marker at 1 m covers about 490 px.
        min_roundness: smallest accepted ratio of the blob's minor to major second-moment
            axis, 0-1 (1 for a disc, ~0.53 for a half disc, 0.2 for a 3 x 15 px bar). The
            default also refuses markers partly hidden by the body: their centroid is off by
            1-3 px, which is 6-18 cm of depth at 3 m on a 0.3 m baseline, so such a view is
            better treated as not seeing the marker. (Measured on the synthetic scene with
            noise 5 and blur 1: fully visible markers have roundness >= 0.90 in 99 % of
            cases; markers 70-90 % visible <= 0.88, with a median of 0.77.)
        small_area_px: blobs with fewer thresholded pixels than this are held to
            ``min_roundness_small`` instead: on a few pixels the pixel grid alone makes a whole
            disc look elongated (2 cm markers at 5.6 m with f = 600 px, blur 0.8: 13-17 px,
            roundness 0.75-0.98 for 98 % of fully seen ones; the partly seen ones it lets through
            are off by 0.2 px median).
        min_roundness_small: the roundness threshold of such small blobs, 0-1.
        pre_blur_sigma_px: Gaussian blur applied before thresholding only (not before the
            centroid), pixels; 0 for none. Helps segmentation at high noise.
        centroid_margin_px: the centroid window's radius beyond the blob's equivalent radius,
            pixels. It must cover the anti-aliased rim and the blur tail (2.5 px covers a
            Gaussian blur of sigma 1 to 2.5 sigma); larger lets more noise in.
    """

    threshold_mode: str = tunable(
        'fixed', 'fixed: pixels brighter than threshold; local: brighter than their local mean '
        'by local_contrast (uneven lighting)', choices=THRESHOLD_MODES)
    threshold: float = tunable(150.0, 'grey level a marker pixel exceeds (threshold_mode fixed)',
                               '', 0.0, 254.0)
    local_contrast: float = tunable(
        60.0, 'grey levels a marker pixel exceeds its local mean by (threshold_mode local)', '',
        1.0, 254.0)
    local_window_px: int = tunable(
        31, 'side of the local-mean box (threshold_mode local), much larger than a marker',
        'px', 3, 1001, step=2)
    min_area_px: float = tunable(6.0, 'fewest thresholded pixels of a marker (rejects noise)',
                                 'px', 1.0, 1e6)
    max_area_px: float = tunable(
        600.0, 'most thresholded pixels of a marker (rejects lamps, reflections; at least '
        'min_area_px)', 'px', 1.0, 1e6)
    min_roundness: float = tunable(
        0.86, 'smallest minor/major second-moment axis ratio of a marker (1: a disc; refuses '
        'markers partly hidden by the body)', '', 0.0, 1.0)
    small_area_px: float = tunable(
        30.0, 'blobs with fewer thresholded pixels than this are held to min_roundness_small',
        'px', 0.0, 1e6)
    min_roundness_small: float = tunable(
        0.75, 'the roundness threshold of blobs smaller than small_area_px', '', 0.0, 1.0)
    pre_blur_sigma_px: float = tunable(
        0.0, 'Gaussian blur before thresholding only (helps at high noise; 0: none)', 'px',
        0.0, 10.0)
    centroid_margin_px: float = tunable(
        2.5, 'centroid window radius beyond the blob (covers its rim and blur)', 'px',
        0.5, 20.0)

    def __post_init__(self):
        if self.threshold_mode not in THRESHOLD_MODES:
            raise StereoMocapError(f'threshold_mode must be one of {THRESHOLD_MODES}, '
                                   f'got {self.threshold_mode!r}')
        _check_range('threshold', self.threshold, 0.0, 254.0)
        _check_range('local_contrast', self.local_contrast, 1.0, 254.0)
        if (not isinstance(self.local_window_px, int | np.integer) or self.local_window_px < 3
                or self.local_window_px % 2 == 0):
            raise StereoMocapError(
                f'local_window_px must be an odd integer >= 3, got {self.local_window_px!r}')
        _check_range('min_area_px', self.min_area_px, 1.0, 1e6)
        _check_range('max_area_px', self.max_area_px, self.min_area_px, 1e6,
                     upper_text='1e6 and at least min_area_px')
        _check_range('min_roundness', self.min_roundness, 0.0, 1.0)
        _check_range('small_area_px', self.small_area_px, 0.0, 1e6)
        _check_range('min_roundness_small', self.min_roundness_small, 0.0, 1.0)
        _check_range('pre_blur_sigma_px', self.pre_blur_sigma_px, 0.0, 10.0)
        _check_range('centroid_margin_px', self.centroid_margin_px, 0.5, 20.0)


def _check_range(name: str, value, low: float, high: float, upper_text: str | None = None):
    """Raise StereoMocapError unless low <= value <= high (and value is a finite number)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = np.nan
    if not (np.isfinite(number) and low <= number <= high):
        upper = upper_text if upper_text is not None else f'{high:g}'
        raise StereoMocapError(f'{name} must be a number in [{low:g}, {upper}], got {value!r}')


@dataclass(frozen=True)
class Detections:
    """Marker blobs found in one image, in connected-component (raster) order.

    Attributes:
        centres: (M, 2) float64 sub-pixel centroids (x, y), pixels.
        areas: (M,) float64 thresholded pixel counts, px^2.
        roundness: (M,) float64 minor/major second-moment axis ratio, 0-1.
        peak: (M,) float64 brightest grey level in each blob.
    """

    centres: np.ndarray
    areas: np.ndarray
    roundness: np.ndarray
    peak: np.ndarray

    def __len__(self) -> int:
        return int(self.centres.shape[0])

    @classmethod
    def empty(cls) -> 'Detections':
        """No blobs."""
        return cls(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0))


def check_image(image) -> np.ndarray:
    """Return ``image`` as an (H, W) uint8 array, or raise StereoMocapError saying why not."""
    if not isinstance(image, np.ndarray):
        raise StereoMocapError(f'image must be a numpy array, got {type(image).__name__}')
    if image.ndim != 2:
        raise StereoMocapError(f'image must be 2-D (H, W) mono8, got shape {image.shape}')
    if image.dtype != np.uint8:
        raise StereoMocapError(f'image must be uint8 (mono8), got dtype {image.dtype}')
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise StereoMocapError(f'image must be at least 2 x 2 pixels, got {image.shape}')
    return np.ascontiguousarray(image)


def _segment(image: np.ndarray, config: DetectorConfig) -> np.ndarray:
    """(H, W) uint8 mask, 255 where a pixel may belong to a marker."""
    seg = image
    if config.pre_blur_sigma_px > 0:
        seg = cv2.GaussianBlur(image, (0, 0), config.pre_blur_sigma_px)
    if config.threshold_mode == 'fixed':
        _, mask = cv2.threshold(seg, config.threshold, 255, cv2.THRESH_BINARY)
        return mask
    local_mean = cv2.blur(seg, (config.local_window_px, config.local_window_px),
                          borderType=cv2.BORDER_REPLICATE)
    # Saturating uint8 subtraction: pixels darker than their local mean become 0.
    return cv2.compare(cv2.subtract(seg, local_mean), config.local_contrast, cv2.CMP_GT)


_RING_ANGLES = np.arange(_RING_SAMPLES) * (2.0 * np.pi / _RING_SAMPLES)
_RING_COS, _RING_SIN = np.cos(_RING_ANGLES), np.sin(_RING_ANGLES)


def _surround(image: np.ndarray, centres: np.ndarray, radii: np.ndarray, plateau: np.ndarray,
              offsets: np.ndarray) -> np.ndarray:
    """(K, _RING_SAMPLES) grey level of each blob's surround, per direction.

    In each direction, the brightest of samples at ``radii + offsets`` (from just outside the
    rim out to the window's edge). Just outside is what lies under the rim, but a marker at
    the end of a limb has body there and background a little farther out: the brightest
    sample is the body, and the background pixels then simply get no weight.
    """
    r = radii[:, None, None] + offsets[None, :, None]                    # (K, R, 1)
    k = centres.shape[0]
    map_x = (centres[:, 0, None, None] + r * _RING_COS).astype(np.float32).reshape(k, -1)
    map_y = (centres[:, 1, None, None] + r * _RING_SIN).astype(np.float32).reshape(k, -1)
    # Bilinear samples (positions to 1/32 px); remap rounds them to whole grey levels, 0.2 %
    # of a marker's contrast.
    samples = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    ring = samples.reshape(k, len(offsets), _RING_SAMPLES).max(axis=1).astype(np.float64)
    # A sample on another bright blob is not the surround: use the ring's median there.
    median = np.partition(ring, _RING_SAMPLES // 2, axis=1)[:, _RING_SAMPLES // 2, None]
    return np.where(ring > 0.5 * (median + plateau[:, None]), median, ring)


def _weighted_centres(image: np.ndarray, patch: np.ndarray, usable: np.ndarray,
                      direction: np.ndarray, cols: np.ndarray, rows: np.ndarray,
                      centres: np.ndarray, radii: np.ndarray, plateau: np.ndarray,
                      ring_offsets: np.ndarray) -> np.ndarray:
    """One coverage-weighted centroid step for K blobs on (K, S, S) windows.

    Args:
        image: (H, W) uint8, for the surround samples.
        patch: (K, S, S) float64 grey levels of each blob's window.
        usable: (K, S, S) bool, False for window pixels outside the image or on another blob.
        direction: (K, S * S) index of the surround direction each window pixel lies in.
        cols: (K, S) float64 x coordinates of each window's columns, pixels.
        rows: (K, S) float64 y coordinates of each window's rows, pixels.
        centres: (K, 2) current centre estimates, pixels.
        radii: (K,) the blobs' equivalent radii (from their thresholded areas), pixels.
        plateau: (K,) the blobs' plateau grey levels.
        ring_offsets: (R,) surround sample radii beyond ``radii``, pixels; the last one is
            one pixel beyond the window's radius.

    Returns:
        (K, 2) new centre estimates, pixels (the old one where a window has no weight).
    """
    dx = (cols - centres[:, 0, None])[:, None, :]                         # (K, 1, S)
    dy = (rows - centres[:, 1, None])[:, :, None]                         # (K, S, 1)
    ring = _surround(image, centres, radii, plateau, ring_offsets)
    background = np.take_along_axis(ring, direction, axis=1).reshape(patch.shape)
    contrast = np.maximum(plateau[:, None, None] - background, 1.0)
    coverage = np.clip((patch - background) / contrast, 0.0, 1.0)
    # Anti-aliased circular window: its effective centre is exactly the current estimate.
    window_r = radii + (ring_offsets[-1] - 0.5)
    window = np.clip(window_r[:, None, None] - np.sqrt(dx * dx + dy * dy), 0.0, 1.0)
    weight = coverage * window * usable
    total = weight.sum(axis=(1, 2))
    shift = np.stack([(weight * dx).sum(axis=(1, 2)), (weight * dy).sum(axis=(1, 2))], axis=1)
    good = total > 0
    out = centres.copy()
    out[good] += shift[good] / total[good, None]
    return out


def detect_markers(image: np.ndarray, config: DetectorConfig | None = None) -> Detections:
    """Find marker blobs and measure their sub-pixel centroids.

    Args:
        image: (H, W) uint8 mono8 image.
        config: detection settings; the defaults suit white markers on a dark scene.

    Returns:
        The accepted blobs (centroids in pixels, see the module docstring for the frame).

    Raises:
        StereoMocapError: the image is not a 2-D uint8 array, or config is not a
            DetectorConfig.
    """
    config = DEFAULT_DETECTOR_CONFIG if config is None else config
    if not isinstance(config, DetectorConfig):
        raise StereoMocapError(f'config must be a DetectorConfig, got {type(config).__name__}')
    image = check_image(image)
    mask = _segment(image, config)
    # Labels only; the statistics are cheaper from the foreground pixels (module docstring).
    count, labels = cv2.connectedComponents(mask, connectivity=8, ltype=cv2.CV_32S)
    if count <= 1:
        return Detections.empty()
    points = cv2.findNonZero(mask).reshape(-1, 2)
    label = labels[points[:, 1], points[:, 0]]
    px, py = points[:, 0].astype(np.float64), points[:, 1].astype(np.float64)
    areas = np.bincount(label, minlength=count).astype(np.float64)
    areas[0] = np.inf  # label 0 is the background; keeps the divisions below finite
    mx = np.bincount(label, px, count) / areas
    my = np.bincount(label, py, count) / areas
    # Second moments about the mean, from sums over the component's pixels.
    sxx = np.bincount(label, px * px, count) / areas - mx * mx + _PIXEL_VARIANCE
    syy = np.bincount(label, py * py, count) / areas - my * my + _PIXEL_VARIANCE
    sxy = np.bincount(label, px * py, count) / areas - mx * my
    mean_var = 0.5 * (sxx + syy)
    spread = np.sqrt(0.25 * (sxx - syy) ** 2 + sxy ** 2)
    roundness = np.sqrt(np.maximum(mean_var - spread, 0.0) / (mean_var + spread))
    accept = ((areas >= config.min_area_px) & (areas <= config.max_area_px)
              & (roundness >= np.where(areas < config.small_area_px,
                                       config.min_roundness_small, config.min_roundness)))
    ids = np.flatnonzero(accept)
    if ids.size == 0:
        return Detections.empty()

    # Peak and plateau (90th percentile, robust to noise on the peak) of each kept blob.
    values = image[points[:, 1], points[:, 0]]
    order = np.lexsort((values, label))
    starts = np.concatenate([[0], np.cumsum(np.bincount(label, minlength=count))])
    n = (starts[ids + 1] - starts[ids])
    peak = values[order[starts[ids] + n - 1]].astype(np.float64)
    plateau = values[order[starts[ids] + np.floor(0.9 * (n - 1)).astype(np.intp)]]
    plateau = plateau.astype(np.float64)

    areas, roundness = areas[ids], roundness[ids]
    centres = np.stack([mx[ids], my[ids]], axis=1)
    radii = np.sqrt(areas / np.pi)
    ring_offsets = np.arange(_RING_START_PX, config.centroid_margin_px + 1.0 + 1e-9, 1.0)
    if ring_offsets[-1] < config.centroid_margin_px + 1.0 - 1e-9:
        ring_offsets = np.append(ring_offsets, config.centroid_margin_px + 1.0)
    # One window size for all blobs, with a pixel of slack for the re-centring and the ring.
    half = int(np.ceil(radii.max() + config.centroid_margin_px)) + 2
    height, width = image.shape
    steps = np.arange(-half, half + 1)
    origin = np.rint(centres).astype(np.intp)
    cols = origin[:, 0, None] + steps                                       # (K, S)
    rows = origin[:, 1, None] + steps                                       # (K, S)
    inside = (((cols >= 0) & (cols < width))[:, None, :]
              & ((rows >= 0) & (rows < height))[:, :, None])
    cols_c, rows_c = np.clip(cols, 0, width - 1), np.clip(rows, 0, height - 1)
    patch = image[rows_c[:, :, None], cols_c[:, None, :]].astype(np.float64)
    window_labels = labels[rows_c[:, :, None], cols_c[:, None, :]]
    # Another blob's pixels inside the window are not this blob's rim.
    own = ids[:, None, None]
    usable = inside & ((window_labels == 0) | (window_labels == own))
    cols, rows = cols.astype(np.float64), rows.astype(np.float64)
    # Each window pixel's surround direction, fixed from the first estimate: re-centring moves
    # by a fraction of a pixel, which changes the direction only near the centre, where the
    # blob covers the pixel fully and the background does not matter.
    angle = np.arctan2((rows - centres[:, 1, None])[:, :, None],
                       (cols - centres[:, 0, None])[:, None, :])
    direction = (np.rint(angle * (_RING_SAMPLES / (2.0 * np.pi))).astype(np.intp)
                 % _RING_SAMPLES).reshape(ids.size, -1)
    # Twice: the second pass centres the window (and its noise) on the blob.
    for _ in range(2):
        centres = _weighted_centres(image, patch, usable, direction, cols, rows, centres,
                                    radii, plateau, ring_offsets)
    return Detections(centres, areas, roundness, peak)


DEFAULT_DETECTOR_CONFIG = DetectorConfig()
