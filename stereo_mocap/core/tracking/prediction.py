"""3D occlusion prediction for the 16 joints: where a vanished joint is now.

The paper (method.md, section 3) predicts a joint that disappears from its past positions with
weighting coefficients; ``WeightedHistoryPredictor`` is that predictor, made aware of uneven
time steps. ``ConstantVelocityKalmanPredictor`` is the usual alternative: a per-joint
position/velocity Kalman filter. Both follow the ``OcclusionPredictor`` interface, so the
reconstruction picks one by name (``make_predictor``).

Frames and units: points are (16, 3) metres in any fixed frame (the reconstruction uses the
world frame); stamps are seconds, strictly increasing from one ``update`` to the next. Rows
follow ``JOINT_NAMES``.

Bad input is handled so that it can never poison the state: a joint flagged as measured whose
point is NaN or infinite is treated as not measured and reported in the returned
``UpdateReport``; a stamp that does not increase raises ``StereoMocapError`` (the caller decides
whether to ``reset()``, e.g. when a bag loops back in time).

Whether a prediction is still worth using is the caller's decision: ``time_since_measured``
gives each joint's age, and ``track_states`` turns ages into TRACKED / PREDICTED / LOST with a
timeout.

How well they do (``test/test_prediction.py``; the procedural motions at 30 fps, error at the
last hidden frame, mean over joints and motions; weighted / Kalman defaults):

============  =========  =========  =========
gap (frames)      3         10         20
============  =========  =========  =========
error (cm)    4.1 / 3.3  19 / 18    49 / 51
============  =========  =========  =========

Hands and feet swing through a large part of a cycle in 10 frames, which no constant-velocity
model follows; holding the velocity for at most ``max_extrapolation_s`` and predicting limbs
relative to the (usually visible) pelvis does better. For human motion we recommend
``make_predictor('kalman', root_relative=True, max_extrapolation_s=0.1)``: over a 10-frame gap
with the pelvis seen, 11.5 cm on ``walk`` (14.6 cm plain), 7.2 on ``walk_across`` (9.4), 8.3 on
``squat_jump`` (28). The plain classes keep the textbook behaviour by default (no cap).
"""

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from stereo_mocap.core.body.skeleton import JOINT_NAMES, NUM_JOINTS
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.states import TrackState

# Paper-style weights for the last three measured steps, newest first (see
# WeightedHistoryPredictor for why these).
DEFAULT_WEIGHTS: tuple[float, ...] = (0.5, 0.3, 0.2)


@dataclass(frozen=True)
class UpdateReport:
    """What one ``update`` did with its input.

    Attributes:
        used: (16,) bool, joints whose measurement entered the predictor's state.
        rejected: (16,) bool, joints flagged as measured whose point was NaN or infinite;
            they were treated as not measured.
        problems: human-readable messages, one per kind of rejected input (empty when clean).
    """

    used: np.ndarray
    rejected: np.ndarray
    problems: tuple[str, ...]


@runtime_checkable
class OcclusionPredictor(Protocol):
    """Common interface of the 3D occlusion predictors."""

    def reset(self) -> None:
        """Forget everything (every joint becomes never seen)."""

    def update(self, stamp_s: float, points: np.ndarray, measured: np.ndarray) -> UpdateReport:
        """Add one frame: (16, 3) points in metres, (16,) bool measured flags, stamp in s."""

    def predict(self, stamp_s: float) -> np.ndarray:
        """(16, 3) predicted positions in metres at ``stamp_s``; NaN for joints never seen."""

    def time_since_measured(self, stamp_s: float) -> np.ndarray:
        """(16,) seconds since each joint was last measured; inf for joints never seen."""


def _as_stamp(stamp_s) -> float:
    stamp = float(stamp_s)
    if not np.isfinite(stamp):
        raise StereoMocapError(f'stamp must be a finite time in seconds, got {stamp_s!r}')
    return stamp


class _PredictorBase:
    """Input checks, stamp ordering and last-measured bookkeeping shared by the predictors."""

    def __init__(self, max_extrapolation_s: float | None):
        if max_extrapolation_s is not None and not max_extrapolation_s > 0:
            raise StereoMocapError(
                f'max_extrapolation_s must be positive seconds or None, '
                f'got {max_extrapolation_s!r}')
        self.max_extrapolation_s = max_extrapolation_s
        self.reset()

    def reset(self) -> None:
        """Forget everything (every joint becomes never seen)."""
        self._stamp: float | None = None
        self._last_measured_s = np.full(NUM_JOINTS, -np.inf)
        self._reset_state()

    def _reset_state(self) -> None:
        raise NotImplementedError

    @property
    def last_stamp_s(self) -> float | None:
        """Stamp of the latest ``update`` in seconds, None before the first."""
        return self._stamp

    def _check_update(self, stamp_s, points, measured) -> tuple[float, np.ndarray, np.ndarray,
                                                                 UpdateReport]:
        stamp = _as_stamp(stamp_s)
        if self._stamp is not None and not stamp > self._stamp:
            raise StereoMocapError(
                f'stamps must increase: got {stamp:.6f} s after {self._stamp:.6f} s '
                f'(call reset() when the input jumps back in time, e.g. a looping bag)')
        points = np.asarray(points, dtype=np.float64)
        measured = np.asarray(measured)
        if points.shape != (NUM_JOINTS, 3):
            raise StereoMocapError(f'points must be ({NUM_JOINTS}, 3) metres, got {points.shape}')
        if measured.shape != (NUM_JOINTS,) or measured.dtype != bool:
            raise StereoMocapError(
                f'measured must be a ({NUM_JOINTS},) bool array, got shape {measured.shape} '
                f'dtype {measured.dtype}')
        finite = np.all(np.isfinite(points), axis=1)
        rejected = measured & ~finite
        used = measured & finite
        problems = ()
        if rejected.any():
            names = ', '.join(JOINT_NAMES[j] for j in np.flatnonzero(rejected))
            problems = (f'non-finite points flagged as measured were ignored: {names}',)
        self._stamp = stamp
        self._last_measured_s[used] = stamp
        return stamp, points, used, UpdateReport(used, rejected, problems)

    def _check_predict(self, stamp_s) -> float:
        stamp = _as_stamp(stamp_s)
        if self._stamp is not None and stamp < self._stamp:
            raise StereoMocapError(
                f'cannot predict at {stamp:.6f} s, before the latest update at '
                f'{self._stamp:.6f} s')
        return stamp

    def _horizon(self, stamp: float) -> np.ndarray:
        """(16,) seconds to extrapolate from each joint's last measurement (capped)."""
        horizon = stamp - self._last_measured_s
        if self.max_extrapolation_s is not None:
            # Beyond the cap the joint is held where it was heading: limbs swing back and
            # forth, so extrapolating a velocity for longer mostly adds error.
            horizon = np.minimum(horizon, self.max_extrapolation_s)
        return horizon

    def time_since_measured(self, stamp_s: float) -> np.ndarray:
        """(16,) seconds since each joint was last measured; inf for joints never seen.

        Args:
            stamp_s: the time to measure the age at, seconds (not before the latest update).
        """
        return self._check_predict(stamp_s) - self._last_measured_s


class WeightedHistoryPredictor(_PredictorBase):
    """The paper's predictor: extrapolate with a weighted mean of the recent measured steps.

    For evenly spaced frames the prediction one frame ahead is the paper's

        p_hat(t+1) = p(t) + sum_k w_k (p(t-k+1) - p(t-k)),  k = 1..K,  sum_k w_k = 1,

    i.e. the last position plus a weighted mean of the last K measured displacements. With
    uneven stamps each displacement is divided by its own time step, giving K velocities whose
    weighted mean v_hat is extrapolated from the last measurement:
    ``p_hat(t) = p(t_last) + v_hat * (t - t_last)``. Because the weights sum to 1, a
    constant-velocity trajectory is predicted exactly, at any gap length.

    Why the default ``(0.5, 0.3, 0.2)``: the newest step matters most (limbs accelerate, and
    an older step lags behind the motion: these weights lag by 0.7 frames more than the
    newest step alone), while spreading the weight over three steps averages the
    triangulation noise in the velocity (its variance drops to 0.5^2 + 0.3^2 + 0.2^2 = 0.38 of
    a single step's). On the procedural motions with 3 mm point noise it beat the single step
    (1,) at every gap (5.1 / 19.3 / 48.7 cm against 5.1 / 19.9 / 54.6 cm at 3 / 10 / 20
    frames); on noise-free points the single step is better for short gaps (3.6 against 4.4
    cm at 3 frames), but measured points are never noise-free.

    A joint with fewer measured steps than weights uses the weights it has, renormalised; a
    joint measured once is held still. Steps longer than ``max_step_s`` (the joint was hidden
    in between) are not used as velocities: the mean velocity across an occlusion is stale.
    """

    def __init__(self, weights=DEFAULT_WEIGHTS, max_step_s: float = 0.2,
                 max_extrapolation_s: float | None = None):
        """Create the predictor.

        Args:
            weights: (K,) non-negative weights of the K newest measured steps, newest first;
                they are normalised to sum to 1.
            max_step_s: seconds; a step between two measurements further apart than this
                restarts the joint's history.
            max_extrapolation_s: seconds; extrapolate the velocity at most this long after
                the last measurement and hold the position afterwards (None: no cap).
        """
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.size == 0 or not np.all(np.isfinite(w)) or np.any(w < 0) or not w.sum() > 0:
            raise StereoMocapError(
                f'weights must be non-negative with a positive sum, got {weights!r}')
        if not max_step_s > 0:
            raise StereoMocapError(f'max_step_s must be positive seconds, got {max_step_s!r}')
        self.weights = w / w.sum()
        self.max_step_s = float(max_step_s)
        super().__init__(max_extrapolation_s)

    def _reset_state(self) -> None:
        k = self.weights.size
        # Ring of the K + 1 newest measurements per joint, newest in slot 0.
        self._history = np.full((NUM_JOINTS, k + 1, 3), np.nan)
        self._history_s = np.full((NUM_JOINTS, k + 1), np.nan)
        self._velocity = np.zeros((NUM_JOINTS, 3))

    def update(self, stamp_s: float, points: np.ndarray, measured: np.ndarray) -> UpdateReport:
        """Add one frame.

        Args:
            stamp_s: capture time, seconds, greater than the previous update's.
            points: (16, 3) metres; rows of unmeasured joints are ignored (may be NaN).
            measured: (16,) bool, joints measured in this frame.

        Returns:
            Which joints were used and which were rejected as non-finite.

        Raises:
            StereoMocapError: bad shapes, or a stamp that does not increase.
        """
        previous_s = self._history_s[:, 0].copy()
        stamp, points, used, report = self._check_update(stamp_s, points, measured)
        if not used.any():
            return report
        # A long step means the joint was hidden: start its history afresh.
        stale = used & ~(stamp - previous_s <= self.max_step_s)
        self._history[stale] = np.nan
        self._history_s[stale] = np.nan
        self._history[used] = np.roll(self._history[used], 1, axis=1)
        self._history_s[used] = np.roll(self._history_s[used], 1, axis=1)
        self._history[used, 0] = points[used]
        self._history_s[used, 0] = stamp
        steps = np.diff(self._history_s[used], axis=1) * -1.0          # (n, K) s, newest first
        displacement = self._history[used, :-1] - self._history[used, 1:]   # (n, K, 3) m
        valid = np.isfinite(steps) & (steps > 0)
        weights = np.where(valid, self.weights, 0.0)
        total = weights.sum(axis=1)
        with np.errstate(invalid='ignore', divide='ignore'):
            velocities = np.where(valid[..., None], displacement / steps[..., None], 0.0)
            velocity = np.einsum('nk,nki->ni', weights, velocities) / total[:, None]
        self._velocity[used] = np.where(total[:, None] > 0, velocity, 0.0)
        return report

    def predict(self, stamp_s: float) -> np.ndarray:
        """(16, 3) predicted positions, metres, at ``stamp_s`` (NaN for joints never seen).

        Args:
            stamp_s: seconds, not before the latest update.
        """
        stamp = self._check_predict(stamp_s)
        horizon = np.where(np.isfinite(self._last_measured_s), self._horizon(stamp), 0.0)
        return self._history[:, 0] + self._velocity * horizon[:, None]

    @property
    def velocities(self) -> np.ndarray:
        """(16, 3) m/s, each joint's current weighted velocity estimate (0 when unknown)."""
        return self._velocity.copy()


class ConstantVelocityKalmanPredictor(_PredictorBase):
    """A per-joint constant-velocity Kalman filter: state (position m, velocity m/s) per joint.

    Each joint has a 6-state filter [x, y, z, vx, vy, vz]. The motion model is continuous
    white-noise acceleration with spectral density ``process_noise`` q (m^2/s^3): over a step
    dt the position/velocity covariance of each axis grows by
    ``q * [[dt^3/3, dt^2/2], [dt^2/2, dt]]``, which is exact for uneven steps. Measurements
    are positions with isotropic noise of standard deviation ``measurement_noise`` (m).
    Because the three axes share one model and noise, each joint's 6 x 6 covariance is
    block-diagonal with three equal 2 x 2 blocks; one 2 x 2 block per joint is stored.

    A joint's first measurement sets its position, with velocity 0 and standard deviation
    ``initial_velocity_std`` (m/s). Unmeasured frames leave the filter at its last
    measurement; prediction and the next measurement propagate from there in one step
    (identical to propagating frame by frame for this linear model).
    """

    def __init__(self, process_noise: float = 20.0, measurement_noise: float = 0.005,
                 initial_velocity_std: float = 1.0, max_extrapolation_s: float | None = None):
        """Create the filter.

        Args:
            process_noise: q, m^2/s^3, white-acceleration spectral density. Its square root
                over sqrt(dt) is the typical unmodelled acceleration (q = 20 at 30 fps:
                about 25 m/s^2, limb swings of human motion).
            measurement_noise: m, standard deviation of a measured 3D point per axis.
            initial_velocity_std: m/s, the velocity uncertainty of a newly seen joint.
            max_extrapolation_s: seconds; extrapolate at most this long after the last
                measurement and hold the position afterwards (None: no cap).
        """
        for name, value in (('process_noise', process_noise),
                            ('measurement_noise', measurement_noise),
                            ('initial_velocity_std', initial_velocity_std)):
            if not (np.isfinite(value) and value > 0):
                raise StereoMocapError(f'{name} must be positive and finite, got {value!r}')
        self.process_noise = float(process_noise)
        self.measurement_noise = float(measurement_noise)
        self.initial_velocity_std = float(initial_velocity_std)
        super().__init__(max_extrapolation_s)

    def _reset_state(self) -> None:
        self._position = np.full((NUM_JOINTS, 3), np.nan)
        self._velocity = np.zeros((NUM_JOINTS, 3))
        # Per joint [[P_pp, P_pv], [P_pv, P_vv]] per axis: m^2, m^2/s, m^2/s^2.
        self._covariance = np.zeros((NUM_JOINTS, 2, 2))

    def update(self, stamp_s: float, points: np.ndarray, measured: np.ndarray) -> UpdateReport:
        """Add one frame.

        Args:
            stamp_s: capture time, seconds, greater than the previous update's.
            points: (16, 3) metres; rows of unmeasured joints are ignored (may be NaN).
            measured: (16,) bool, joints measured in this frame.

        Returns:
            Which joints were used and which were rejected as non-finite.

        Raises:
            StereoMocapError: bad shapes, or a stamp that does not increase.
        """
        last_s = self._last_measured_s.copy()
        stamp, points, used, report = self._check_update(stamp_s, points, measured)
        r = self.measurement_noise ** 2
        new = used & ~np.isfinite(last_s)
        self._position[new] = points[new]
        self._velocity[new] = 0.0
        self._covariance[new] = np.array([[r, 0.0], [0.0, self.initial_velocity_std ** 2]])
        seen = used & ~new
        if seen.any():
            dt = stamp - last_s[seen]                                           # (n,) s
            # Predict: x <- F x, P <- F P F^T + Q with F = [[1, dt], [0, 1]].
            position = self._position[seen] + self._velocity[seen] * dt[:, None]
            p = self._covariance[seen]
            q = self.process_noise
            ppp = p[:, 0, 0] + 2 * dt * p[:, 0, 1] + dt ** 2 * p[:, 1, 1] + q * dt ** 3 / 3
            ppv = p[:, 0, 1] + dt * p[:, 1, 1] + q * dt ** 2 / 2
            pvv = p[:, 1, 1] + q * dt
            # Correct with H = [1, 0]: the gain is the same for the three axes.
            s = ppp + r
            gain_p, gain_v = ppp / s, ppv / s
            innovation = points[seen] - position                                # (n, 3) m
            self._position[seen] = position + gain_p[:, None] * innovation
            self._velocity[seen] = self._velocity[seen] + gain_v[:, None] * innovation
            self._covariance[seen] = np.stack([
                np.stack([(1 - gain_p) * ppp, (1 - gain_p) * ppv], axis=-1),
                np.stack([(1 - gain_p) * ppv, pvv - gain_v * ppv], axis=-1)], axis=-2)
        return report

    def predict(self, stamp_s: float) -> np.ndarray:
        """(16, 3) predicted positions, metres, at ``stamp_s`` (NaN for joints never seen).

        Args:
            stamp_s: seconds, not before the latest update.
        """
        stamp = self._check_predict(stamp_s)
        horizon = np.where(np.isfinite(self._last_measured_s), self._horizon(stamp), 0.0)
        return self._position + self._velocity * horizon[:, None]

    def position_std(self, stamp_s: float) -> np.ndarray:
        """(16,) m, standard deviation per axis of each predicted position (NaN: never seen).

        Useful as a search radius when a vanished marker is looked for again.

        Args:
            stamp_s: seconds, not before the latest update.
        """
        stamp = self._check_predict(stamp_s)
        dt = np.where(np.isfinite(self._last_measured_s), stamp - self._last_measured_s, 0.0)
        p = self._covariance
        variance = (p[:, 0, 0] + 2 * dt * p[:, 0, 1] + dt ** 2 * p[:, 1, 1]
                    + self.process_noise * dt ** 3 / 3)
        return np.where(np.isfinite(self._last_measured_s), np.sqrt(variance), np.nan)

    @property
    def velocities(self) -> np.ndarray:
        """(16, 3) m/s, each joint's filtered velocity at its last measurement (0: unknown)."""
        return self._velocity.copy()


class RootRelativePredictor(_PredictorBase):
    """Predict the pelvis on its own and every other joint relative to it.

    A person's limbs swing back and forth about the body while the body itself moves
    smoothly. Splitting the two lets each be extrapolated for as long as it stays
    predictable: the root (pelvis) with ``root`` in world coordinates, the other joints'
    offsets from the root with ``offsets`` (typically with ``max_extrapolation_s`` set, so a
    hidden limb holds its pose relative to a body that keeps walking). Offsets are formed
    from the measured root, or from the root's prediction in a frame where the root is
    hidden.
    """

    def __init__(self, root: OcclusionPredictor, offsets: OcclusionPredictor):
        """Create the predictor from two fresh predictors (both are reset here).

        Args:
            root: predicts the root joint (row 0), world frame.
            offsets: predicts rows 1-15 relative to the root (row 0 is not used).
        """
        self.root = root
        self.offsets = offsets
        super().__init__(None)

    def _reset_state(self) -> None:
        self.root.reset()
        self.offsets.reset()

    def update(self, stamp_s: float, points: np.ndarray, measured: np.ndarray) -> UpdateReport:
        """Add one frame.

        Args:
            stamp_s: capture time, seconds, greater than the previous update's.
            points: (16, 3) metres; rows of unmeasured joints are ignored (may be NaN).
            measured: (16,) bool, joints measured in this frame.

        Returns:
            Which joints were used and which were rejected as non-finite.

        Raises:
            StereoMocapError: bad shapes, or a stamp that does not increase.
        """
        stamp, points, used, report = self._check_update(stamp_s, points, measured)
        only_root = np.zeros(NUM_JOINTS, dtype=bool)
        only_root[0] = used[0]
        self.root.update(stamp, np.where(only_root[:, None], points, 0.0), only_root)
        root = points[0] if used[0] else self.root.predict(stamp)[0]
        relative = used.copy()
        relative[0] = False
        if not np.all(np.isfinite(root)):
            relative[:] = False          # the root was never seen: no offsets yet
        offsets = np.where(relative[:, None], points - root, 0.0)
        self.offsets.update(stamp, offsets, relative)
        return report

    def predict(self, stamp_s: float) -> np.ndarray:
        """(16, 3) predicted positions, metres, at ``stamp_s`` (NaN for joints never seen).

        Args:
            stamp_s: seconds, not before the latest update.
        """
        stamp = self._check_predict(stamp_s)
        root = self.root.predict(stamp)[0]
        out = root + self.offsets.predict(stamp)
        out[0] = root
        return out


PREDICTORS = {
    'weighted': WeightedHistoryPredictor,
    'kalman': ConstantVelocityKalmanPredictor,
}


def make_predictor(name: str, root_relative: bool = False, **params) -> OcclusionPredictor:
    """Build an occlusion predictor by name.

    Args:
        name: ``'weighted'`` (``WeightedHistoryPredictor``, the paper's) or ``'kalman'``
            (``ConstantVelocityKalmanPredictor``).
        root_relative: wrap two of them in a ``RootRelativePredictor``: the root with
            ``params`` minus ``max_extrapolation_s`` (the body moves smoothly), the offsets
            with ``params`` as given.
        **params: keyword arguments of that class's constructor.

    Raises:
        StereoMocapError: an unknown name or parameter.
    """
    if name not in PREDICTORS:
        raise StereoMocapError(
            f'unknown predictor {name!r}: choose one of {", ".join(sorted(PREDICTORS))}')
    try:
        if root_relative:
            root_params = {k: v for k, v in params.items() if k != 'max_extrapolation_s'}
            return RootRelativePredictor(PREDICTORS[name](**root_params),
                                         PREDICTORS[name](**params))
        return PREDICTORS[name](**params)
    except TypeError as error:
        raise StereoMocapError(f'bad parameters for the {name!r} predictor: {error}') from None


def track_states(time_since_measured_s: np.ndarray, timeout_s: float) -> np.ndarray:
    """Per-joint state from the age of its last measurement.

    Args:
        time_since_measured_s: (16,) seconds, from ``time_since_measured`` (0 = measured now,
            inf = never seen).
        timeout_s: seconds; a prediction older than this is LOST.

    Returns:
        (16,) uint8 ``TrackState`` values: TRACKED at age 0, PREDICTED up to the timeout,
        LOST beyond it.
    """
    age = np.asarray(time_since_measured_s, dtype=np.float64)
    states = np.full(age.shape, TrackState.LOST, dtype=np.uint8)
    states[age <= timeout_s] = TrackState.PREDICTED
    states[age == 0.0] = TrackState.TRACKED
    return states
