"""Stamp discipline and what the stages hand each other, for the pipeline and the graph.

One implementation for ``StereoPipeline`` and the nodes: small state machines, pure (no
clock of their own, no ROS); the caller passes stamps (integer nanoseconds, exact) and, where
waiting is involved, the current time.

- ``StampOrder``: one rule for every stream's stamps. A stamp after the last is the next;
  one at or before it is late or a duplicate (a frame delivered twice, or out of order): it
  is dropped and counted, never processed, so outputs stay strictly monotonic; only a jump
  back of more than ``reset_jump_s`` (1 s: a bag or scene starting again) is a new
  sequence, and whatever consumes the stream resets. A late frame used to reset the
  tracker, the reconstruction and the solver's held angles.
- ``StampPairer``: left and right observations in, pairs out by equal stamp (within a
  tolerance), from a bounded buffer per side; while one camera is silent, the other's
  items go out alone (one-view pairs). Whatever it releases is stamped strictly after
  whatever it released before: an item at or before that is dropped and counted (late,
  duplicate, or stale: a lagging camera's backlog after the other went on alone), never
  released. Frames that can no longer pair and stamps missing between consecutive pairs
  are counted. On a new sequence the buffers are cleared (counted) and the pair that
  follows is marked ``restarted``, so its consumer resets too.
- ``pair_recorded_stamps``: a recording's two streams of stamps paired by a
  ``StampPairer`` in recording order, with what it takes to pair them when nothing pairs
  (the calibration's bag input).
- ``HintGate``: one tracker's images in, released in order with the hint to use. An image
  waits (at most ``wait_s`` from its arrival) for the hint computed from the image before
  it, so the hint loop closes the same way whatever the timing (the pipeline's rule: hints
  of pair t go with pair t + 1); after the wait it goes on with the newest hint there is,
  which the tracker then carries to the image's stamp (``MarkerTracker.update``). A hint is
  used once.
- ``PersonSkeleton`` and ``PersonWatch``: the person model's skeleton, the one owner of the
  bone lengths, and when it changed (the triangulator then publishes it, latched, and the
  solver switches to it).
- ``sent_observation``, ``sent_hints``, ``sent_points``: what a stage's output is after a
  trip through its message (float32 pixels and metres, NaN where LOST), so the pipeline
  hands its stages the very values the graph's nodes receive.

The triangulator node feeds its joints_2d messages to a ``StampPairer``; each lk_tracker
node feeds its images and hints to a ``HintGate`` (with a timer for the wait); the
skeleton_solver asks a ``StampOrder``. ``StereoPipeline`` runs the same ones.
"""

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from stereo_mocap.core.body.skeleton import Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.tracking.observation import MarkerHints, ViewObservation
from stereo_mocap.core.tunables import tunable

SIDES = ('left', 'right')
_NS_PER_S = 1_000_000_000


def ns_to_seconds(stamp_ns: int) -> float:
    """Float seconds of an integer-nanosecond stamp, exactly as the nodes compute them.

    ``int seconds + nanoseconds * 1e-9``, the formula of ``ros.conversions.stamp_to_seconds``,
    so the pipeline and the graph hand the core bit-identical stamps.
    """
    seconds, nanoseconds = divmod(int(stamp_ns), _NS_PER_S)
    return seconds + nanoseconds * 1e-9


def seconds_to_ns(stamp_s: float) -> int:
    """Integer nanoseconds of a float-seconds stamp (rounded)."""
    return round(float(stamp_s) * _NS_PER_S)


RESET_JUMP_S = 1.0


class StampOrder:
    """One stream's stamp order: the next stamp, a late one (dropped), or a new sequence.

    Args:
        reset_jump_s: a stamp more than this before the last one starts a new sequence,
            seconds (> 0); one less far back is late, or a duplicate when equal.
    """

    NEXT, LATE, RESTART = 'next', 'late', 'restart'

    def __init__(self, reset_jump_s: float = RESET_JUMP_S):
        if not float(reset_jump_s) > 0.0:
            raise StereoMocapError(f'reset_jump_s must be > 0 s, got {reset_jump_s!r}')
        self.reset_jump_ns = seconds_to_ns(reset_jump_s)
        self.late = 0          # stamps before the last (dropped)
        self.duplicates = 0    # stamps equal to the last (dropped)
        self.restarts = 0      # new sequences
        self.reset()

    def reset(self) -> None:
        """Forget the last stamp (the counters are kept)."""
        self.last_ns: int | None = None

    def check(self, stamp_ns: int) -> str:
        """``NEXT`` (noted as the last), ``LATE`` (not noted: drop it) or ``RESTART`` (noted)."""
        stamp_ns = int(stamp_ns)
        if self.last_ns is not None and stamp_ns <= self.last_ns:
            if self.last_ns - stamp_ns <= self.reset_jump_ns:
                if stamp_ns == self.last_ns:
                    self.duplicates += 1
                else:
                    self.late += 1
                return self.LATE
            self.restarts += 1
            self.last_ns = stamp_ns
            return self.RESTART
        self.last_ns = stamp_ns
        return self.NEXT

    @property
    def dropped(self) -> int:
        """Late and duplicate stamps dropped so far."""
        return self.late + self.duplicates

    def counters(self) -> dict[str, int]:
        """'late', 'duplicate' (both dropped) and 'reset' (new sequences) so far."""
        return {'late': self.late, 'duplicate': self.duplicates, 'reset': self.restarts}


# ------------------------------------------------------------------------------ pairing


@dataclass(frozen=True)
class StampPair:
    """A left and a right item of one stereo pair.

    Attributes:
        stamp_ns: the pair's stamp (the left item's), integer nanoseconds.
        left, right: the two items (observations, messages: whatever was added).
        restarted: the first pair of a new sequence (the stamps went back): reset whatever
            consumes the pairs before using it.
        skipped: stamps missing between the previous pair and this one (frames lost
            upstream or left unpaired), estimated from the shortest pair interval seen.
        missing: 'left' or 'right' for a one-view pair (that camera silent past the
            pairer's ``camera_timeout_s``; its item is None), else None.
    """

    stamp_ns: int
    left: Any
    right: Any
    restarted: bool = False
    skipped: int = 0
    missing: str | None = None


@dataclass(frozen=True)
class PairingResult:
    """What one ``StampPairer.add`` did.

    Attributes:
        pair: the pair completed by the item, or None.
        unpaired: (count, why) for the frames given up on by this call (evicted from a full
            buffer, older than the pair last released, or left over from the old sequence).
        restarted: the item's stamp went back by more than ``reset_jump_s``: the buffers were
            cleared first.
        dropped: why the item itself was dropped, or None: 'late' or 'duplicate' (at or
            before its side's last stamp, ``StampOrder``), 'stale' (at or before the stamp
            of the pair last released: the other camera went on alone past it).
        alone: one-view pairs released by the call, oldest first (the other camera silent
            past ``camera_timeout_s``).
    """

    pair: StampPair | None = None
    unpaired: tuple[tuple[int, str], ...] = ()
    restarted: bool = False
    dropped: str | None = None
    alone: tuple[StampPair, ...] = ()


class StampPairer:
    """Pairs left and right items by equal stamp; releases them strictly in stamp order.

    Every pair it releases, two-view or one-view, is stamped after the one before (until a
    new sequence): an item stamped at or before the last pair released is dropped and
    counted, on arrival (late, duplicate, stale) or from the buffers (unpaired), so the
    buffers only ever hold items that can still go out.

    Args:
        tolerance_ns: largest stamp difference of a pair, nanoseconds (>= 0).
        buffer_size: unpaired items kept per side (>= 1); the oldest goes first.
        reset_jump_s: a side's stamp more than this before its last starts a new sequence;
            one less far back is late and dropped (``StampOrder``), seconds.
        camera_timeout_s: when one side's items have come for this long (by their stamps)
            with none from the other side in between (the other camera or its tracker
            silent), they are released alone, as one-view pairs, until the other sends
            again, seconds (0: never; pairs only). A side that is only behind still sends,
            and is waited for as before.
    """

    def __init__(self, tolerance_ns: int = 1_000_000, buffer_size: int = 10,
                 reset_jump_s: float = RESET_JUMP_S, camera_timeout_s: float = 0.0):
        if int(tolerance_ns) != tolerance_ns or tolerance_ns < 0:
            raise StereoMocapError(f'tolerance_ns must be an integer >= 0, got {tolerance_ns!r}')
        if int(buffer_size) != buffer_size or buffer_size < 1:
            raise StereoMocapError(f'buffer_size must be an integer >= 1, got {buffer_size!r}')
        if not float(camera_timeout_s) >= 0.0:
            raise StereoMocapError(f'camera_timeout_s must be >= 0, got {camera_timeout_s!r}')
        self.tolerance_ns = int(tolerance_ns)
        self.buffer_size = int(buffer_size)
        self.camera_timeout_ns = seconds_to_ns(camera_timeout_s)
        self.alone = 0       # one-view pairs released (the other camera silent)
        self.pairs = 0       # pairs made
        self.unpaired = 0    # items given up on
        self.stale = 0       # items at or before the last pair released (dropped on arrival)
        self.skipped = 0     # stamps missing between consecutive pairs
        self.restarts = 0    # sequences started again (stamps went back)
        self.silences = dict.fromkeys(SIDES, 0)   # times each camera fell silent
        #: The camera whose items stopped (one-view pairs are being released), or None.
        self.silent: str | None = None
        self._orders = {side: StampOrder(reset_jump_s) for side in SIDES}
        self.reset()

    @property
    def late(self) -> int:
        """Late, duplicate and stale items dropped so far (both sides)."""
        return sum(order.dropped for order in self._orders.values()) + self.stale

    def counters(self) -> dict[str, int]:
        """Every count so far, by name.

        pairs, one_view (one-view pairs), unpaired, skipped, late, duplicate, stale, reset
        and, per camera, silent.<side> (times it fell silent).
        """
        return {'pairs': self.pairs, 'one_view': self.alone, 'unpaired': self.unpaired,
                'skipped': self.skipped,
                'late': sum(order.late for order in self._orders.values()),
                'duplicate': sum(order.duplicates for order in self._orders.values()),
                'stale': self.stale,
                'reset': self.restarts,
                **{f'silent.{side}': count for side, count in self.silences.items()}}

    def reset(self) -> None:
        """Forget the buffered items and the last pair (the counters are kept)."""
        for order in self._orders.values():
            order.reset()
        self._buffers: dict[str, dict[int, Any]] = {side: {} for side in SIDES}
        self._last_pair_ns: int | None = None
        self._interval_ns: int | None = None   # the shortest pair interval seen: 1 / fps
        self._restart_pending = False
        # Per side, the stamp of its first item since the other side's last one (its run).
        self._run_start: dict[str, int | None] = dict.fromkeys(SIDES)

    @property
    def last_pair_ns(self) -> int | None:
        """The stamp of the last pair released (two- or one-view); None before the first."""
        return self._last_pair_ns

    def buffered(self, side: str) -> int:
        """Items waiting for a partner on ``side``."""
        return len(self._buffers[side])

    def add(self, side: str, stamp_ns: int, item: Any) -> PairingResult:
        """Add one side's item; returns the pair it completes, if any, and what was dropped.

        Raises:
            StereoMocapError: ``side`` is not 'left' or 'right'.
        """
        if side not in SIDES:
            raise StereoMocapError(f"side must be 'left' or 'right', got {side!r}")
        stamp_ns = int(stamp_ns)
        restarted = False
        unpaired: list[tuple[int, str]] = []
        order = self._orders[side].check(stamp_ns)
        if order == StampOrder.LATE:
            duplicate = stamp_ns == self._orders[side].last_ns
            return PairingResult(dropped='duplicate' if duplicate else 'late')
        if order == StampOrder.RESTART:
            # A new sequence (a bag or scene starting again): start again; the other side's
            # first item of it is then its next, not another restart.
            for name in SIDES:
                self._give_up(name, list(self._buffers[name]),
                              'frames left over from the old sequence', unpaired)
            self.reset()
            self._orders[side].check(stamp_ns)
            self.restarts += 1
            self._restart_pending = restarted = True
        other = 'right' if side == 'left' else 'left'
        # This side sends, even a frame too old to use: the other side's run of items alone
        # ends here. (A lagging camera's backlog must stop the one-view release, or its
        # current frames would lose the race to the other's, stale one after another.)
        self._run_start[other] = None
        if self._last_pair_ns is not None and stamp_ns <= self._last_pair_ns:
            # The other camera went on alone past this stamp: the item can never go out
            # without the output stepping back in time. (Nor does it start a run alone.)
            self.stale += 1
            return PairingResult(None, tuple(unpaired), restarted, dropped='stale')
        if self._run_start[side] is None:
            self._run_start[side] = stamp_ns
        match = self._partner(self._buffers[other], stamp_ns)
        if match is None:
            buffer = self._buffers[side]
            buffer[stamp_ns] = item
            if len(buffer) > self.buffer_size:
                evicted = sorted(buffer)[:len(buffer) - self.buffer_size]
                self._give_up(side, evicted, 'buffer full', unpaired)
            alone = self._release_alone(side, stamp_ns, unpaired)
            return PairingResult(None, tuple(unpaired), restarted, alone=alone)
        partner = self._buffers[other].pop(match)
        pair_ns = stamp_ns if side == 'left' else match
        left, right = (item, partner) if side == 'left' else (partner, item)
        pair = StampPair(pair_ns, left, right, self._restart_pending, self._skipped(pair_ns))
        # Everything up to this pair can no longer go out (each stream is in order).
        self._drop_released(unpaired)
        self.silent = None
        self._restart_pending = False
        self.pairs += 1
        return PairingResult(pair, tuple(unpaired), restarted)

    def _release_alone(self, side: str, stamp_ns: int,
                       unpaired: list[tuple[int, str]]) -> tuple[StampPair, ...]:
        """``side``'s buffered items as one-view pairs, if the other side is silent.

        Silent: ``side``'s items span more than ``camera_timeout_s`` of stamps with nothing
        from the other side in between. Judged on the items' order and stamps, not a clock,
        so a replay decides alike; a tracker that is behind (a restarted one working
        through its backlog) still sends, and is waited for. The other side's buffered
        items at or before the last one released are given up on (into ``unpaired``).
        """
        other = 'right' if side == 'left' else 'left'
        if not self.camera_timeout_ns or stamp_ns - self._run_start[side] <= \
                self.camera_timeout_ns:
            return ()
        buffer = self._buffers[side]
        out = []
        # The buffers hold only items after the last pair released (_drop_released), so
        # these go out in stamp order after it.
        for stamp in sorted(buffer):
            item = buffer.pop(stamp)
            left, right = (item, None) if side == 'left' else (None, item)
            out.append(StampPair(stamp, left, right, self._restart_pending,
                                 self._skipped(stamp), missing=other))
            self._restart_pending = False
        self._drop_released(unpaired)
        self.alone += len(out)
        if out and self.silent != other:
            self.silent = other
            self.silences[other] += 1
        return tuple(out)

    def _drop_released(self, unpaired: list[tuple[int, str]]) -> None:
        """Give up on the buffered items at or before the pair last released."""
        for name in SIDES:
            old = [s for s in self._buffers[name] if s <= self._last_pair_ns]
            self._give_up(name, old, 'frames older than the last pair', unpaired)

    def _give_up(self, side: str, stamps: list[int], why: str,
                 unpaired: list[tuple[int, str]]) -> None:
        """Remove ``side``'s items of ``stamps`` from its buffer, counted as unpaired."""
        for stamp in stamps:
            del self._buffers[side][stamp]
        if stamps:
            unpaired.append((len(stamps), f'{side} {why}'))
            self.unpaired += len(stamps)

    def _partner(self, buffer: dict[int, Any], stamp_ns: int) -> int | None:
        best = None
        for candidate in buffer:
            gap = abs(candidate - stamp_ns)
            if gap <= self.tolerance_ns and (best is None or gap < abs(best - stamp_ns)):
                best = candidate
        return best

    def _skipped(self, stamp_ns: int) -> int:
        last, self._last_pair_ns = self._last_pair_ns, stamp_ns
        if last is None or stamp_ns <= last:
            return 0
        gap = stamp_ns - last
        if self._interval_ns is None or gap < self._interval_ns:
            self._interval_ns = gap
        missing = max(0, round(gap / self._interval_ns) - 1)
        self.skipped += missing
        return missing


class SilenceWatch:
    """Which streams have sent nothing for a while, by the caller's clock.

    ``StampPairer`` tells a silent camera by the other camera's stamps; when both stop there
    are no stamps to go by, and only a clock can tell. The triangulator asks this one at
    each report.

    Args:
        timeout_s: a stream that sent nothing for longer than this is silent, seconds (> 0).
        names: the streams ('left', 'right').
    """

    def __init__(self, timeout_s: float, names: tuple[str, ...] = SIDES):
        if not float(timeout_s) > 0.0:
            raise StereoMocapError(f'timeout_s must be > 0 s, got {timeout_s!r}')
        self.timeout_s = float(timeout_s)
        self._heard: dict[str, float | None] = dict.fromkeys(names)
        self.episodes = 0     # times every stream fell silent together
        self._all_silent = False

    def heard(self, name: str, now_s: float) -> None:
        """Stream ``name`` sent something at ``now_s`` (seconds, any monotonic clock)."""
        self._heard[name] = float(now_s)

    def silent(self, now_s: float) -> tuple[str, ...]:
        """The streams that have sent before but nothing for longer than the timeout.

        A stream that never sent is not silent (it has not started); every stream silent at
        once counts one more ``episodes`` when it begins.
        """
        out = tuple(name for name, heard in self._heard.items()
                    if heard is not None and now_s - heard > self.timeout_s)
        everyone = len(out) == len(self._heard)
        if everyone and not self._all_silent:
            self.episodes += 1
        self._all_silent = everyone
        return out

    def quiet_for(self, name: str, now_s: float) -> float | None:
        """Seconds since ``name`` last sent, None if it never did."""
        heard = self._heard[name]
        return None if heard is None else now_s - heard


@dataclass(frozen=True)
class RecordedPairs:
    """Two recorded streams' stamps paired (``pair_recorded_stamps``).

    Attributes:
        pairs: (left stamp, right stamp) of each pair, integer nanoseconds, in the order
            they completed.
        counts: stamps read per side, {'left': n, 'right': n}.
        closest_gap_ns: the smallest left-right stamp difference there is, ns (the tolerance
            it would take to pair anything), None when a side has no stamp.
    """

    pairs: tuple[tuple[int, int], ...]
    counts: dict[str, int]
    closest_gap_ns: int | None

    def unpaired(self, side: str) -> int:
        """Stamps of ``side`` left out (no partner within the tolerance, late, duplicate)."""
        return self.counts[side] - len(self.pairs)


def pair_recorded_stamps(stamps: Iterable[tuple[str, int]], tolerance_ns: int,
                         buffer_size: int = 100) -> RecordedPairs:
    """Pair a recording's left and right stamps as the graph does, with a ``StampPairer``.

    Args:
        stamps: (side, stamp ns) in recording order, side 'left' or 'right'.
        tolerance_ns: largest stamp difference of a pair, ns.
        buffer_size: stamps held per side waiting for a partner: how far (in frames) one
            stream may be recorded behind the other and still pair. Stamps are small, so
            it can be far more generous than a live graph's.
    """
    pairer = StampPairer(tolerance_ns, buffer_size)
    pairs = []
    seen: dict[str, list[int]] = {side: [] for side in SIDES}
    for side, stamp_ns in stamps:
        seen[side].append(int(stamp_ns))
        pair = pairer.add(side, stamp_ns, int(stamp_ns)).pair
        if pair is not None:
            pairs.append((pair.left, pair.right))
    return RecordedPairs(tuple(pairs), {side: len(seen[side]) for side in SIDES},
                         _closest_gap_ns(seen['left'], seen['right']))


def _closest_gap_ns(left: list[int], right: list[int]) -> int | None:
    if not left or not right:
        return None
    others = np.sort(np.asarray(right, dtype=np.int64))
    ours = np.asarray(left, dtype=np.int64)
    after = np.clip(np.searchsorted(others, ours), 0, len(others) - 1)
    before = np.clip(after - 1, 0, len(others) - 1)
    return int(min(np.abs(others[after] - ours).min(), np.abs(others[before] - ours).min()))


# ------------------------------------------------------------------------------ hints


@dataclass(frozen=True)
class HintGateConfig:
    """Tunables of a tracker's hint gate.

    Attributes:
        wait_s: longest wait of an image for the hint computed from the image before it,
            seconds from the image's arrival (0: never wait). Waiting makes the loop close as
            in ``StereoPipeline`` whenever the triangulator answers within it; a graph that
            cannot keep up stops waiting by itself, because a backlog's images arrived long
            ago.
        give_up_after: after this many waits in a row ended without any hint arriving (no
            triangulator, or the other camera's tracker gone), images stop waiting until a
            hint arrives again.
        max_pending: images held at most; beyond, the oldest goes on without waiting.
        reset_jump_s: an image stamped more than this before the last starts a new
            sequence (the tracker resets); one less far back is late and dropped
            (``StampOrder``), seconds.
    """

    wait_s: float = tunable(
        0.05, 'an image waits at most this long (from its arrival) for the hint computed from '
        'the image before it (0: never wait)', 's', 0.0, 10.0, name='hint_wait_s')
    give_up_after: int = tunable(
        3, 'after this many waits in a row without any hint, stop waiting until hints come '
        'again', '', 1, 1000, name='hint_wait_give_up')
    max_pending: int = 30
    reset_jump_s: float = tunable(
        RESET_JUMP_S, 'an image stamped more than this before the last starts a new sequence '
        '(tracker reset); one less far back, or equal, is late: dropped', 's', 1e-6, 1e6)

    def __post_init__(self):
        if not 0.0 <= float(self.wait_s) <= 10.0:
            raise StereoMocapError(f'wait_s must be in [0, 10] s, got {self.wait_s!r}')
        if int(self.give_up_after) != self.give_up_after or self.give_up_after < 1:
            raise StereoMocapError(
                f'give_up_after must be an integer >= 1, got {self.give_up_after!r}')
        if int(self.max_pending) != self.max_pending or self.max_pending < 1:
            raise StereoMocapError(
                f'max_pending must be an integer >= 1, got {self.max_pending!r}')
        if not float(self.reset_jump_s) > 0.0:
            raise StereoMocapError(f'reset_jump_s must be > 0 s, got {self.reset_jump_s!r}')


@dataclass(frozen=True)
class ReleasedImage:
    """An image the tracker may process now, with what to process it with.

    Attributes:
        stamp_ns: the image's stamp, integer nanoseconds.
        item: what was pushed with it (the image, a message).
        hints: the hints to use (stamped; the tracker carries them to the image), or None.
        restart: the image starts a new sequence (its stamp went back): reset the tracker
            before processing it.
        waited_s: how long it was held for its hint, seconds.
        timed_out: it went on without the hint of the image before it.
    """

    stamp_ns: int
    item: Any
    hints: MarkerHints | None
    restart: bool = False
    waited_s: float = 0.0
    timed_out: bool = False


@dataclass
class _Pending:
    stamp_ns: int
    item: Any
    arrival_s: float
    restart: bool


class HintGate:
    """Holds one tracker's images until the hint computed from the image before is there.

    Args:
        config: tunables.

    Use: ``push`` each image as it arrives, ``offer`` each hint as it arrives (with the
    stamp of the image pair it was computed from), and after either (and when
    ``deadline()`` passes) process what ``release(now)`` returns, in order.
    """

    def __init__(self, config: HintGateConfig | None = None):
        self.config = config or HintGateConfig()
        self.timeouts = 0     # images that went on without the previous image's hint
        self.waits = 0        # images that had to wait for it (and got it or timed out)
        self.unknown_hints = 0   # hints for images this gate never released (ignored)
        self.order = StampOrder(self.config.reset_jump_s)   # and its late/duplicate counts
        self.reset()

    def counters(self) -> dict[str, int]:
        """hint_waits, hint_timeouts, unknown_hints and the images' late, duplicate, reset."""
        return {'hint_waits': self.waits, 'hint_timeouts': self.timeouts,
                'unknown_hints': self.unknown_hints, **self.order.counters()}

    def reset(self) -> None:
        """Forget the images, hints and stamps (the counters are kept)."""
        self._pending: deque[_Pending] = deque()
        self._released: deque[int] = deque(maxlen=256)   # stamps released, oldest first
        self._hint: tuple[int, MarkerHints] | None = None
        self._misses = 0
        self.order.reset()
        self._waiting_since: float | None = None

    @property
    def pending(self) -> int:
        """Images held."""
        return len(self._pending)

    @property
    def previous_ns(self) -> int | None:
        """The stamp of the last image released (whose hint the next one waits for)."""
        return self._released[-1] if self._released else None

    def push(self, stamp_ns: int, item: Any, now_s: float) -> bool:
        """An image arrived at ``now_s`` (seconds, any monotonic clock).

        Returns:
            False when it is late or a duplicate (``StampOrder``): dropped, never released.
        """
        order = self.order.check(stamp_ns)
        if order == StampOrder.LATE:
            return False
        self._pending.append(_Pending(int(stamp_ns), item, float(now_s),
                                      order == StampOrder.RESTART))
        return True

    def offer(self, source_ns: int, hints: MarkerHints, source_s: float | None = None) -> None:
        """A hint arrived, computed from the image pair of stamp ``source_ns``.

        Hints without a stamp get the pair's (``source_s`` seconds if given, else
        ``ns_to_seconds(source_ns)``). A hint for an image this gate did not release (before
        a restart) is ignored; one older than the hint held is dropped.
        """
        source_ns = int(source_ns)
        if source_ns not in self._released:
            self.unknown_hints += 1
            return
        self._misses = 0
        if self._hint is not None and self._hint[0] > source_ns:
            return
        stamp_s = ns_to_seconds(source_ns) if source_s is None else float(source_s)
        self._hint = (source_ns, hints.stamped(stamp_s))

    def deadline(self) -> float | None:
        """When the image at the head stops waiting (seconds, the caller's clock), or None."""
        if not self._pending or not self._should_wait():
            return None
        return self._pending[0].arrival_s + self.config.wait_s

    def release(self, now_s: float) -> list[ReleasedImage]:
        """The images that may be processed now, oldest first (removed from the gate)."""
        out = []
        while self._pending:
            head = self._pending[0]
            if head.restart:
                self._pending.popleft()
                self._released.clear()
                self._hint = None
                self._misses = 0
                self._waiting_since = None
                out.append(self._out(head, None, now_s, restart=True))
                continue
            previous = self.previous_ns
            if previous is None:
                self._pending.popleft()
                out.append(self._out(head, None, now_s))
                continue
            if self._hint is not None and self._hint[0] == previous:
                self._pending.popleft()
                out.append(self._out(head, self._take_hint(), now_s))
                continue
            waiting = self._should_wait()
            if waiting and now_s < head.arrival_s + self.config.wait_s:
                if self._waiting_since is None:
                    self._waiting_since = now_s
                    self.waits += 1
                break
            # Waited long enough (or not at all): go on with the newest hint there is.
            self._pending.popleft()
            if waiting:
                self._misses += 1
            self.timeouts += 1
            out.append(self._out(head, self._take_hint(), now_s, timed_out=True))
        return out

    def _should_wait(self) -> bool:
        config = self.config
        if config.wait_s <= 0.0 or self._misses >= config.give_up_after:
            return False
        if len(self._pending) > config.max_pending:
            return False
        # A queued restart ends the old sequence: its images go on without waiting.
        return not any(p.restart for p in self._pending)

    def _take_hint(self) -> MarkerHints | None:
        hint, self._hint = self._hint, None
        return None if hint is None else hint[1]

    def _out(self, pending: _Pending, hints, now_s: float, restart: bool = False,
             timed_out: bool = False) -> ReleasedImage:
        waited = 0.0 if self._waiting_since is None else max(0.0, now_s - self._waiting_since)
        self._waiting_since = None
        self._released.append(pending.stamp_ns)
        return ReleasedImage(pending.stamp_ns, pending.item, hints, restart, waited, timed_out)


# ------------------------------------------------------------------------------ the person


@dataclass(frozen=True)
class PersonSkeleton:
    """The person's skeleton as the reconstruction holds it (what ``/skeleton/person`` carries).

    Attributes:
        skeleton: the person's segment offsets and pelvis height.
        version: the person model's version (increments when the skeleton changes).
        calibrated: whether the calibration is done (the skeleton is held from now on).
        stamp_ns: the stamp of the pair after which it holds, None before the first pair.
    """

    skeleton: Skeleton
    version: int
    calibrated: bool
    stamp_ns: int | None = None


class PersonWatch:
    """Says when the person's skeleton changed: time to publish it, or to hand it on."""

    def __init__(self):
        self._last: tuple | None = None

    def reset(self) -> None:
        """Forget the last person seen: the next one counts as changed."""
        self._last = None

    def changed(self, person: PersonSkeleton) -> bool:
        """Whether ``person`` differs from the one seen last (its stamp aside); notes it."""
        key = (person.version, person.calibrated, np.asarray(person.skeleton.offsets).tobytes(),
               float(person.skeleton.pelvis_height))
        if key == self._last:
            return False
        self._last = key
        return True


# ------------------------------------------------------------------------------ message precision


def _float32(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float64).astype(np.float32).astype(np.float64)


def sent_observation(observation: ViewObservation) -> ViewObservation:
    """A tracker's observation as the triangulator reads it from its joints_2d cloud.

    Pixels, errors and blobs rounded to float32; positions NaN where LOST.
    """
    lost = observation.states == TrackState.LOST
    positions = np.where(lost[:, None], np.nan, _float32(observation.positions))
    return ViewObservation(positions, observation.states, _float32(observation.errors),
                           _float32(observation.blobs))


def sent_hints(hints: MarkerHints) -> MarkerHints:
    """Hints as a tracker reads them from its joints_2d_hint cloud (the stamp is kept).

    Positions and velocities rounded to float32; positions NaN and velocities 0 where LOST.
    """
    lost = (hints.states == TrackState.LOST)[:, None]
    return MarkerHints(np.where(lost, np.nan, _float32(hints.positions)), hints.states,
                       hints.stamp_s, np.where(lost, 0.0, _float32(hints.velocities)))


def sent_points(points: np.ndarray, states: np.ndarray) -> np.ndarray:
    """(16, 3) joints as the solver reads them from /skeleton/points: float32, NaN if LOST."""
    lost = (np.asarray(states) == TrackState.LOST)[:, None]
    return np.where(lost, np.nan, _float32(points))
