"""Per-camera marker tracker: pyramidal Lucas-Kanade, snapped to detected marker blobs.

The paper (method.md, sections 2 and 3) tracks each joint marker with pyramidal LK
(Bouguet's coarse-to-fine scheme, ``cv2.calcOpticalFlowPyrLK``, ``maxLevel`` = levels - 1) and
searches the neighbourhood of a vanished marker's prediction for its return. Per frame:

1. Detect the marker blobs (``detection.detect_markers``).
2. Labels: a joint with a TRACKED hint adopts the blob nearest the hint (within
   ``search_radius_px``), replacing its own track: initial labelling and swap correction.
3. Tracking: every other joint TRACKED in the previous frame is flowed from the previous image
   with pyramidal LK (on the images with ``lk_floor`` subtracted, so LK follows the markers
   and not the body; started at the joint's constant-velocity prediction), checked by flowing
   back (forward-backward error), and snapped to the nearest detected blob within
   ``snap_radius_px``. Markers are blobs, so snapping removes
   LK's drift; a track that fails LK, the forward-backward check or the snap is not TRACKED.
4. Re-acquisition: a joint that is not TRACKED and has a PREDICTED hint takes the nearest
   still unclaimed blob within ``search_radius_px`` of the hint.
5. The rest report PREDICTED: at the hint if there is one, else where LK put them or where
   their last motion carries them, for ``predicted_timeout_frames`` frames; then LOST (NaN).

Hints come with a stamp and image velocities (``MarkerHints``). Given the image's own stamp,
the tracker carries the hints to it (position + velocity * (image stamp - hint stamp)) when
they are at most ``hint_max_age_s`` older, and ignores older ones (counted in
``stale_hints``): a hint computed from the previous pair is one frame interval old, a late
one (a busy triangulator) a few.

Each step claims blobs with a minimum-total-distance assignment (``linear_sum_assignment``)
among the blobs no earlier step took, so two joints never share a blob: a shared blob is how
identity swaps start. Blobs nobody claims are reported for labelling and epipolar search.

Frames: pixel coordinates of this camera's (distorted) image, x right, y down, pixel centres
at integer coordinates. The tracker knows nothing of the other camera or of ROS.
"""

from dataclasses import dataclass, field

import cv2
import numpy as np

from stereo_mocap.core.assignment import linear_sum_assignment
from stereo_mocap.core.body.skeleton import NUM_JOINTS
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.tracking.detection import DetectorConfig, check_image, detect_markers
from stereo_mocap.core.tracking.observation import MarkerHints, ViewObservation
from stereo_mocap.core.tunables import tunable

# Without a hint, a PREDICTED joint's extrapolated velocity halves every frame: a marker that
# vanished usually went behind the body or stopped, and a bounded guess (at most one more
# frame's motion in total) cannot run off across the image during the timeout.
_VELOCITY_DECAY = 0.5
# Assignment cost of a pair outside the gate: larger than any sum of real distances, so the
# assignment first maximises the number of gated pairs, then minimises their distance.
_NO_PAIR = 1e9


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of one camera's marker tracker.

    The defaults were chosen on the synthetic scene (markers ~8.5 px across at 3 m, the
    closest neighbours 15-45 px away) and should suit markers of 5-15 px.

    Attributes:
        window_px: LK integration window side at every pyramid level, pixels, odd, 5-101.
            15 rather than the common 21: at the coarse levels a window covers
            ``window_px * 2**level`` image pixels, and at 21 it takes in the whole arm and
            its static neighbours, which drag a small marker's flow (arm_wave: window 21
            loses the wrist 20 and the elbow 30 times in 3 s, window 15 loses the elbow once
            and never the wrist). Much smaller windows stop covering a marker seen from close
            up.
        pyramid_levels: number of pyramid levels, 1-8 (``maxLevel`` = levels - 1; 1 is plain
            single-level LK). The paper uses 3-5; 4 follows a 40 px/frame wrist, 1 and 2
            lose it in the first frame.
        fb_max_error_px: largest accepted forward-backward LK error, pixels, > 0. A track
            that converged on its marker comes back to within ~0.05 px; one that slid off
            comes back pixels away.
        snap_radius_px: a tracked joint snaps to the nearest blob within this distance of
            its LK position, pixels, > 0. LK lands within ~0.1 px of a fully seen marker and
            within ~3 px of a half-hidden one; keep it under half the closest marker spacing
            (~15 px at 3 m).
        search_radius_px: neighbourhood searched around a hint (label or prediction) for a
            blob, pixels, > 0: the paper's 8-neighbourhood search, with a radius. 12 px
            allows for a prediction a marker diameter and a half off; only blobs no other
            joint claimed are searched.
        predicted_timeout_frames: frames a joint that lost its marker and gets no hint keeps
            reporting PREDICTED before it turns LOST, >= 0 (15: half a second at 30 fps).
        lk_floor: grey level subtracted (saturating at 0) from both images before LK, so LK
            sees the bright markers and not the body: a limb's silhouette edges dominate the
            coarse pyramid levels around a small marker and drag its flow along the limb
            (the aperture problem). 0 tracks the raw image; 0-254. The default, 100, is
            above the body's brightest shading (80) and well below a marker (255); it must
            stay well below the markers' grey level (lower it, or use 0, for dim markers).
        predict_motion: start LK at the joint's constant-velocity prediction
            (``OPTFLOW_USE_INITIAL_FLOW``) instead of at its last position, so LK only has
            to find the change of motion since the last frame (a swinging wrist's ~40 px
            becomes ~14 px). A joint starts from rest when labelled or re-acquired.
        lk_max_iterations: LK iterations per pyramid level, 1-1000.
        lk_epsilon_px: LK stops iterating at a level when the update is smaller, pixels, > 0.
        hint_max_age_s: the oldest hints used, seconds from the hints' stamp to the image's
            (0-10); older ones are ignored. A hint from the previous pair is one frame
            interval old (33 ms at 30 fps). 0.1 s: three frames at 30 fps, twelve at 120 fps,
            where markers move a few pixels a frame, inside ``search_radius_px``. Hints or
            images without a stamp are used as they are.
        detector: marker blob detection settings.
    """

    window_px: int = tunable(15, 'LK window side at every pyramid level (odd)', 'px', 5, 101,
                             step=2)
    pyramid_levels: int = tunable(4, 'pyramid levels (1 = single-level LK)', '', 1, 8)
    fb_max_error_px: float = tunable(1.0, 'largest accepted forward-backward LK error', 'px',
                                     1e-6, 1000.0)
    snap_radius_px: float = tunable(
        3.0, 'a tracked joint snaps to the nearest blob within this distance', 'px',
        1e-6, 1000.0)
    search_radius_px: float = tunable(12.0, 'radius searched around a hint for a blob', 'px',
                                      1e-6, 1000.0)
    predicted_timeout_frames: int = tunable(
        15, 'frames a joint without marker stays PREDICTED before it is LOST', '',
        0, 1_000_000)
    lk_floor: float = tunable(100.0, 'grey level subtracted before LK so it follows the markers',
                              '', 0.0, 254.0)
    predict_motion: bool = tunable(True, 'start LK at the constant-velocity prediction')
    lk_max_iterations: int = tunable(30, 'LK iterations per pyramid level', '', 1, 1000)
    lk_epsilon_px: float = tunable(0.01, 'LK convergence threshold', 'px', 1e-9, 10.0)
    hint_max_age_s: float = tunable(
        0.1, 'use hints at most this much older than the image (their stamp to its); they are '
        'carried to the image with their velocities', 's', 0.0, 10.0)
    detector: DetectorConfig = field(default_factory=DetectorConfig)

    def __post_init__(self):
        _check_int('window_px', self.window_px, 5, 101)
        if self.window_px % 2 == 0:
            raise StereoMocapError(f'window_px must be an odd integer in [5, 101], '
                                   f'got {self.window_px}')
        _check_int('pyramid_levels', self.pyramid_levels, 1, 8)
        _check_number('fb_max_error_px', self.fb_max_error_px, 0.0, 1000.0, open_low=True)
        _check_number('snap_radius_px', self.snap_radius_px, 0.0, 1000.0, open_low=True)
        _check_number('search_radius_px', self.search_radius_px, 0.0, 1000.0, open_low=True)
        _check_int('predicted_timeout_frames', self.predicted_timeout_frames, 0, 1_000_000)
        _check_number('lk_floor', self.lk_floor, 0.0, 254.0)
        if not isinstance(self.predict_motion, bool | np.bool_):
            raise StereoMocapError(
                f'predict_motion must be True or False, got {self.predict_motion!r}')
        _check_int('lk_max_iterations', self.lk_max_iterations, 1, 1000)
        _check_number('lk_epsilon_px', self.lk_epsilon_px, 0.0, 10.0, open_low=True)
        _check_number('hint_max_age_s', self.hint_max_age_s, 0.0, 10.0)
        if not isinstance(self.detector, DetectorConfig):
            raise StereoMocapError(
                f'detector must be a DetectorConfig, got {type(self.detector).__name__}')

    @property
    def max_level(self) -> int:
        """OpenCV's 0-based ``maxLevel``: pyramid_levels - 1."""
        return self.pyramid_levels - 1


def _check_int(name: str, value, low: int, high: int) -> None:
    """Raise StereoMocapError unless ``value`` is an integer in [low, high]."""
    if (isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer)
            or not low <= value <= high):
        raise StereoMocapError(f'{name} must be an integer in [{low}, {high}], got {value!r}')


def _check_number(name: str, value, low: float, high: float, open_low: bool = False) -> None:
    """Raise StereoMocapError unless ``value`` is a number in [low, high] (or (low, high])."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = np.nan
    above = number > low if open_low else number >= low
    if isinstance(value, bool | np.bool_) or not (above and number <= high):
        bracket = '(' if open_low else '['
        raise StereoMocapError(
            f'{name} must be a number in {bracket}{low:g}, {high:g}], got {value!r}')


def _assign(targets: np.ndarray, blobs: np.ndarray, free: np.ndarray,
            radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Match targets to free blobs within ``radius``, minimising the total distance.

    Args:
        targets: (J, 2) pixels; rows with NaN take part in nothing.
        blobs: (M, 2) pixels.
        free: (M,) bool, blobs still available.
        radius: gate, pixels.

    Returns:
        blob: (J,) index of each target's blob, -1 for none.
        distance: (J,) pixels to that blob, NaN for none.
    """
    blob = np.full(len(targets), -1, dtype=np.intp)
    distance = np.full(len(targets), np.nan)
    if len(targets) == 0 or not np.any(free):
        return blob, distance
    d = np.linalg.norm(targets[:, None, :] - blobs[None, :, :], axis=2)     # NaN rows stay NaN
    gated = (d <= radius) & free[None, :]
    rows, cols = np.flatnonzero(gated.any(axis=1)), np.flatnonzero(gated.any(axis=0))
    if rows.size == 0:
        return blob, distance
    sub = d[np.ix_(rows, cols)]
    cost = np.where(gated[np.ix_(rows, cols)], sub, _NO_PAIR)
    r, c = linear_sum_assignment(cost)
    real = cost[r, c] < _NO_PAIR
    blob[rows[r[real]]] = cols[c[real]]
    distance[rows[r[real]]] = sub[r[real], c[real]]
    return blob, distance


class MarkerTracker:
    """Tracks the 16 joint markers through one camera's image stream.

    Args:
        config: tracker settings (defaults: ``TrackerConfig()``).

    Typical use: label the joints once (TRACKED hints, e.g. from the reconstruction's
    initial labelling), then call ``update`` per image with the reconstruction's hints.

    Example:
        >>> import numpy as np
        >>> tracker = MarkerTracker()
        >>> obs = tracker.update(np.zeros((480, 640), np.uint8))   # nothing labelled yet
        >>> obs.positions.shape, int(obs.states.max()), obs.blobs.shape
        ((16, 2), 0, (0, 2))
    """

    def __init__(self, config: TrackerConfig | None = None):
        self.config = config if config is not None else TrackerConfig()
        if not isinstance(self.config, TrackerConfig):
            raise StereoMocapError(
                f'config must be a TrackerConfig, got {type(self.config).__name__}')
        self._win = (self.config.window_px, self.config.window_px)
        self._criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT,
                          self.config.lk_max_iterations, self.config.lk_epsilon_px)
        self.stale_hints = 0   # hints ignored as older than hint_max_age_s (never reset)
        self.reset()

    def reset(self) -> None:
        """Forget everything: all joints LOST, no previous image, any image size accepted."""
        self._positions = np.full((NUM_JOINTS, 2), np.nan)
        self._velocity = np.zeros((NUM_JOINTS, 2))
        self._states = np.full(NUM_JOINTS, TrackState.LOST, dtype=np.uint8)
        self._unseen = np.zeros(NUM_JOINTS, dtype=np.int64)   # frames since last TRACKED
        self._previous: np.ndarray | None = None   # the last image as LK sees it (a copy)
        self._shape: tuple[int, int] | None = None

    @property
    def image_shape(self) -> tuple[int, int] | None:
        """(H, W) of the stream being tracked, None before the first image."""
        return self._shape

    def _flow(self, image: np.ndarray, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward-backward pyramidal LK of ``joints`` from the previous image to ``image``.

        Args:
            image: (H, W) uint8, the new image as LK sees it (floor subtracted).
            joints: (J,) indices of the joints to flow from their last positions.

        Returns:
            positions: (J, 2) LK positions in ``image``, pixels (NaN where LK failed).
            fb_error: (J,) forward-backward error, pixels (NaN where LK failed).
        """
        # The images, not prebuilt pyramids: OpenCV 5.1's Python binding rejects a pyramid
        # (a tuple of arrays) as calcOpticalFlowPyrLK's image argument, so each call builds
        # both pyramids itself (about 0.2 ms each at 640 x 480).
        start = self._positions[joints].astype(np.float32).reshape(-1, 1, 2)
        flags = 0
        guess = None
        if self.config.predict_motion:
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
            guess = (self._positions[joints] + self._velocity[joints]).astype(np.float32)
            guess = guess.reshape(-1, 1, 2)
        forward, status, _ = cv2.calcOpticalFlowPyrLK(
            self._previous, image, start, guess, winSize=self._win,
            maxLevel=self.config.max_level, criteria=self._criteria, flags=flags)
        # Backward from where forward ended, started symmetrically (motion reversed).
        back_guess = None
        if self.config.predict_motion:
            back_guess = (forward.reshape(-1, 2) - self._velocity[joints]).astype(np.float32)
            back_guess = back_guess.reshape(-1, 1, 2)
        backward, back_status, _ = cv2.calcOpticalFlowPyrLK(
            image, self._previous, forward, back_guess, winSize=self._win,
            maxLevel=self.config.max_level, criteria=self._criteria, flags=flags)
        forward = forward.reshape(-1, 2).astype(np.float64)
        fb_error = np.linalg.norm(backward.reshape(-1, 2) - self._positions[joints], axis=1)
        ok = (status.ravel() == 1) & (back_status.ravel() == 1) & np.isfinite(fb_error)
        h, w = image.shape
        ok &= (forward[:, 0] >= 0) & (forward[:, 0] <= w - 1)
        ok &= (forward[:, 1] >= 0) & (forward[:, 1] <= h - 1)
        forward[~ok] = np.nan
        fb_error[~ok] = np.nan
        return forward, fb_error

    def update(self, image: np.ndarray, hints: MarkerHints | None = None,
               stamp_s: float | None = None) -> ViewObservation:
        """Track the markers into a new image.

        Args:
            image: (H, W) uint8 mono8 image, the same size as the stream's first image.
            hints: labels (TRACKED), predictions (PREDICTED) or nothing (LOST) per joint,
                in this camera's pixels; None for no hints.
            stamp_s: the image's capture stamp, seconds. With it, stamped hints are carried
                to it with their velocities, or ignored if more than ``hint_max_age_s``
                older; without it (None) hints are used as they are.

        Returns:
            Positions (pixels), states, errors and the blobs no joint claimed. ``errors``
            (pixels): for a joint tracked by LK, how far the snap moved it; for one placed
            by a label or found by the search, its distance from the hint; for an LK track
            that failed the snap, its forward-backward error; NaN otherwise.

        Raises:
            StereoMocapError: the image is not 2-D uint8, its size differs from the stream's,
                or ``hints`` is not a MarkerHints. The tracker's state is left as it was.
        """
        image = check_image(image)
        if self._shape is not None and image.shape != self._shape:
            raise StereoMocapError(
                f'image size changed mid-stream: got {image.shape[1]} x {image.shape[0]}, '
                f'the stream is {self._shape[1]} x {self._shape[0]} (call reset() first)')
        if hints is not None and not isinstance(hints, MarkerHints):
            raise StereoMocapError(f'hints must be MarkerHints or None, got '
                                   f'{type(hints).__name__}')
        cfg = self.config
        hints = self._aged(hints, stamp_s)
        # What LK sees, always a new array: the caller (a ROS callback, a camera driver) may
        # reuse its buffer, and this image is kept as the next frame's previous image.
        if cfg.lk_floor > 0:
            lk_image = cv2.subtract(image, cfg.lk_floor)
        else:
            lk_image = np.array(image, dtype=np.uint8, copy=True, order='C')
        blobs = detect_markers(image, cfg.detector).centres
        free = np.ones(len(blobs), dtype=bool)

        if hints is None:
            hint_pos = np.full((NUM_JOINTS, 2), np.nan)
            hint_state = np.full(NUM_JOINTS, TrackState.LOST, dtype=np.uint8)
        else:
            hint_pos, hint_state = hints.positions, hints.states
        has_hint = np.all(np.isfinite(hint_pos), axis=1)
        label = has_hint & (hint_state == TrackState.TRACKED)
        prediction = has_hint & (hint_state == TrackState.PREDICTED)

        states = np.full(NUM_JOINTS, TrackState.LOST, dtype=np.uint8)
        positions = np.full((NUM_JOINTS, 2), np.nan)
        errors = np.full(NUM_JOINTS, np.nan)
        claimed = np.full(NUM_JOINTS, -1, dtype=np.intp)

        # 2. Labels override everything, including the joint's own track.
        targets = np.where(label[:, None], hint_pos, np.nan)
        blob, dist = _assign(targets, blobs, free, cfg.search_radius_px)
        self._claim(blob, dist, claimed, errors, free)

        # 3. Pyramidal LK for joints tracked in the previous frame, then snap to a blob.
        lk_pos = np.full((NUM_JOINTS, 2), np.nan)
        via_lk = np.zeros(NUM_JOINTS, dtype=bool)
        flowed = (self._states == TrackState.TRACKED) & ~label
        if self._previous is not None and np.any(flowed):
            joints = np.flatnonzero(flowed)
            forward, fb_error = self._flow(lk_image, joints)
            passed = fb_error <= cfg.fb_max_error_px
            lk_pos[joints[passed]] = forward[passed]
            errors[joints] = fb_error          # replaced by the snap distance when it snaps
            blob, dist = _assign(lk_pos, blobs, free, cfg.snap_radius_px)
            self._claim(blob, dist, claimed, errors, free)
            via_lk = blob >= 0

        # 4. Re-acquisition: the neighbourhood of a prediction, among the unclaimed blobs.
        targets = np.where((prediction & (claimed < 0))[:, None], hint_pos, np.nan)
        blob, dist = _assign(targets, blobs, free, cfg.search_radius_px)
        self._claim(blob, dist, claimed, errors, free)

        tracked = claimed >= 0
        positions[tracked] = blobs[claimed[tracked]]
        states[tracked] = TrackState.TRACKED
        # A joint followed by LK carries its motion forward; one placed by a label or found
        # again by the search starts from rest (the paper resets its motion state; and a
        # swap correction's jump is no motion).
        velocity = np.zeros((NUM_JOINTS, 2))
        velocity[via_lk] = positions[via_lk] - self._positions[via_lk]
        unseen = np.where(tracked, 0, self._unseen + 1)

        # 5. Not measured: the hint, else the LK position, else the decaying extrapolation.
        missing = ~tracked
        known = missing & np.all(np.isfinite(self._positions), axis=1)
        extrapolated = self._positions + self._velocity
        velocity[known] = self._velocity[known] * _VELOCITY_DECAY
        guess = np.where(np.all(np.isfinite(lk_pos), axis=1)[:, None], lk_pos, extrapolated)
        timely = known & (unseen <= cfg.predicted_timeout_frames)
        positions[timely] = guess[timely]
        states[timely] = TrackState.PREDICTED
        hinted = missing & has_hint
        positions[hinted] = hint_pos[hinted]
        states[hinted] = TrackState.PREDICTED
        lost = states == TrackState.LOST
        velocity[lost] = 0.0

        unclaimed = blobs[free]
        # Commit the new state only now: nothing above raises after the checks at the top.
        self._positions, self._states = positions, states
        self._velocity, self._unseen = velocity, unseen
        self._previous, self._shape = lk_image, image.shape
        return ViewObservation(positions, states, errors, unclaimed)

    def _aged(self, hints: MarkerHints | None, stamp_s: float | None) -> MarkerHints | None:
        """The hints carried to the image's stamp, or None if they are too old to use."""
        if hints is None or stamp_s is None or not np.isfinite(hints.stamp_s):
            return hints
        age = float(stamp_s) - hints.stamp_s
        if not abs(age) <= self.config.hint_max_age_s:
            self.stale_hints += 1
            return None
        return hints.at(float(stamp_s))

    @staticmethod
    def _claim(blob: np.ndarray, dist: np.ndarray, claimed: np.ndarray, errors: np.ndarray,
               free: np.ndarray) -> None:
        """Record an assignment step's matches: claim the blobs, set the snap distances."""
        got = blob >= 0
        claimed[got] = blob[got]
        errors[got] = dist[got]
        free[blob[got]] = False
