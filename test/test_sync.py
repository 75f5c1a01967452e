"""core.sync: stamp pairing, the trackers' hint gate, stamp jumps and the person's changes."""

import numpy as np
import pytest

from stereo_mocap.core.body.skeleton import NUM_JOINTS, Skeleton
from stereo_mocap.core.errors import StereoMocapError
from stereo_mocap.core.states import TrackState
from stereo_mocap.core.sync import (
    HintGate,
    HintGateConfig,
    PersonSkeleton,
    PersonWatch,
    StampOrder,
    StampPairer,
    ns_to_seconds,
    pair_recorded_stamps,
    seconds_to_ns,
)
from stereo_mocap.core.tracking.observation import MarkerHints

STEP = 100_000_000          # 10 fps, ns
BASE = 2_000_000_000


def _hints(x: float, velocity: float = 0.0, stamp_s: float = float('nan')) -> MarkerHints:
    return MarkerHints(np.full((NUM_JOINTS, 2), x),
                       np.full(NUM_JOINTS, TrackState.PREDICTED, np.uint8), stamp_s,
                       np.full((NUM_JOINTS, 2), velocity))


# ------------------------------------------------------------------------------ stamps


def test_stamp_conversions_match_the_nodes_formula():
    ns = 1_700_000_000_123_456_789
    assert ns_to_seconds(ns) == 1_700_000_000 + 123_456_789 * 1e-9
    assert seconds_to_ns(2.5) == 2_500_000_000


def test_stamp_order_drops_late_and_duplicate_stamps_and_restarts_on_a_real_jump():
    order = StampOrder(reset_jump_s=1.0)
    second = 1_000_000_000
    stamps = (BASE, BASE + STEP, BASE + STEP, BASE, BASE + 2 * STEP, BASE + 2 * STEP - second,
              BASE - 2 * second, BASE - 2 * second + STEP)
    assert [order.check(s) for s in stamps] == [
        'next', 'next', 'late', 'late', 'next', 'late', 'restart', 'next']
    assert (order.duplicates, order.late, order.dropped, order.restarts) == (1, 2, 3, 1)
    with pytest.raises(StereoMocapError, match='reset_jump_s'):
        StampOrder(0.0)


# ------------------------------------------------------------------------------ pairing


def test_pairer_pairs_by_stamp_within_the_tolerance_and_counts_the_rest():
    pairer = StampPairer(tolerance_ns=1_000_000, buffer_size=2)
    assert pairer.add('left', BASE, 'L0').pair is None
    pair = pairer.add('right', BASE + 400_000, 'R0').pair            # 0.4 ms apart
    assert (pair.stamp_ns, pair.left, pair.right, pair.restarted) == (BASE, 'L0', 'R0', False)
    assert pairer.add('left', BASE + STEP, 'L1').pair is None
    assert pairer.add('right', BASE + STEP, 'R1').pair.skipped == 0
    pairer.add('left', BASE + 2 * STEP, 'L2')
    assert pairer.add('right', BASE + 2 * STEP + 2_000_000, 'R2').pair is None   # 2 ms apart
    pairer.add('left', BASE + 3 * STEP, 'L3')
    outcome = pairer.add('right', BASE + 3 * STEP, 'R3')
    assert outcome.pair.left == 'L3' and outcome.pair.skipped == 1   # frame 2 never paired
    assert sorted(outcome.unpaired) == [(1, 'left frames older than the last pair'),
                                        (1, 'right frames older than the last pair')]
    for k in (4, 5, 6):                                   # the right camera is silent
        outcome = pairer.add('left', BASE + k * STEP, f'L{k}')
    assert outcome.unpaired == ((1, 'left buffer full'),)
    assert (pairer.pairs, pairer.unpaired, pairer.skipped) == (3, 3, 1)
    # Right first this time: the pair is still (left, right).
    pairer.add('right', BASE + 7 * STEP, 'R7')
    pair = pairer.add('left', BASE + 7 * STEP, 'L7').pair
    assert (pair.left, pair.right, pair.skipped) == ('L7', 'R7', 3)
    assert (pairer.pairs, pairer.unpaired, pairer.skipped) == (4, 5, 4)


def test_pairer_starts_again_when_the_stamps_go_back():
    pairer = StampPairer(tolerance_ns=1_000_000, buffer_size=10)
    for k in range(3):
        pairer.add('left', BASE + k * STEP, k)
        pairer.add('right', BASE + k * STEP, k)
    pairer.add('left', BASE + 3 * STEP, 'old')               # waits for its partner
    outcome = pairer.add('left', 1_000, 'new')                # a new sequence (a bag loop)
    assert outcome.restarted and outcome.pair is None
    assert pairer.buffered('left') == 1 and pairer.restarts == 1
    pair = pairer.add('right', 1_000, 'new').pair
    assert pair.restarted and pair.skipped == 0 and pair.left == 'new'
    pairer.add('left', 1_000 + STEP, 'next')
    assert not pairer.add('right', 1_000 + STEP, 'next').pair.restarted


def test_pairer_drops_late_and_duplicate_items_without_restarting():
    pairer = StampPairer(tolerance_ns=1_000_000, buffer_size=10)
    for k in range(3):
        pairer.add('left', BASE + k * STEP, k)
        pairer.add('right', BASE + k * STEP, k)
    for side, stamp, cause in (('left', BASE + 2 * STEP, 'duplicate'),
                               ('right', BASE + STEP, 'late')):
        outcome = pairer.add(side, stamp, 'again')
        assert outcome.dropped == cause and outcome.pair is None and not outcome.restarted
    assert (pairer.late, pairer.restarts, pairer.buffered('left')) == (2, 0, 0)
    pairer.add('left', BASE + 3 * STEP, 3)
    pair = pairer.add('right', BASE + 3 * STEP, 3).pair
    assert (pair.left, pair.restarted, pair.skipped) == (3, False, 0)


def test_pairer_releases_one_view_pairs_while_a_camera_is_silent():
    pairer = StampPairer(tolerance_ns=1_000_000, buffer_size=10, camera_timeout_s=0.25)
    for k in range(3):
        pairer.add('left', BASE + k * STEP, f'L{k}')
        pairer.add('right', BASE + k * STEP, f'R{k}')
    # The right camera stops after frame 2: left frames wait until the left runs more than
    # 0.25 s ahead of the right's last stamp, then go out alone, oldest first.
    released = []
    for k in range(3, 9):
        outcome = pairer.add('left', BASE + k * STEP, f'L{k}')
        assert outcome.pair is None
        released += outcome.alone
    assert [p.left for p in released] == ['L3', 'L4', 'L5', 'L6', 'L7', 'L8']
    assert all(p.right is None and p.missing == 'right' for p in released)
    assert [len(pairer.add('left', BASE + 9 * STEP, 'L9').alone)] == [1] and pairer.alone == 7
    # Back: its first frame pairs again.
    pairer.add('right', BASE + 10 * STEP, 'R10')
    pair = pairer.add('left', BASE + 10 * STEP, 'L10').pair
    assert (pair.left, pair.right, pair.missing) == ('L10', 'R10', None)


def _released(outcome) -> list:
    """The pairs one ``add`` released, in the order the triangulator processes them."""
    return list(outcome.alone) + ([outcome.pair] if outcome.pair is not None else [])


def test_a_lagging_cameras_backlog_is_dropped_not_released_back_in_time():
    # Under load one tracker falls more than camera_timeout_s behind: the pairer goes on
    # with the other view alone, then the lagging tracker's backlog arrives. Its items
    # used to be released alone in turn, stamped before the last one-view pair (the soak
    # saw 0.2-1.1 s back): the reconstruction and the solver reset.
    pairer = StampPairer(tolerance_ns=1_000_000, buffer_size=10, camera_timeout_s=0.25)
    released = []
    for k in range(3):
        pairer.add('left', BASE + k * STEP, f'L{k}')
        released += _released(pairer.add('right', BASE + k * STEP, f'R{k}'))
    for k in range(3, 9):                        # the right tracker falls behind
        released += _released(pairer.add('left', BASE + k * STEP, f'L{k}'))
    outcomes = [pairer.add('right', BASE + k * STEP, f'R{k}') for k in range(3, 9)]
    assert [o.dropped for o in outcomes] == ['stale'] * 6
    assert not any(_released(o) for o in outcomes)
    assert [p.stamp_ns for p in released] == [BASE + k * STEP for k in range(9)]
    assert pairer.counters()['stale'] == 6 and pairer.late == 6
    # Caught up: its next frame pairs again (its backlog ended the left's run alone).
    pairer.add('right', BASE + 9 * STEP, 'R9')
    pair = pairer.add('left', BASE + 9 * STEP, 'L9').pair
    assert (pair.left, pair.right, pair.missing, pair.skipped) == ('L9', 'R9', None, 0)


def test_an_old_frame_left_in_a_buffer_never_goes_out_after_a_newer_pair():
    # A left frame waits for a right one that was lost; then the left camera stops and the
    # right goes on alone. When the left comes back alone (the right stopped in turn), its
    # old frame is older than the right's one-view pairs: given up, not released.
    pairer = StampPairer(tolerance_ns=1_000_000, buffer_size=10, camera_timeout_s=0.25)
    pairer.add('left', BASE, 'L0')
    pairer.add('right', BASE, 'R0')
    pairer.add('left', BASE + STEP, 'L1')                      # R1 lost
    released, unpaired = [], []
    for side, frames in (('right', range(2, 7)), ('left', range(7, 11))):
        for k in frames:
            outcome = pairer.add(side, BASE + k * STEP, f'{side[0].upper()}{k}')
            released += _released(outcome)
            unpaired += outcome.unpaired
    stamps = [(p.stamp_ns - BASE) // STEP for p in released]
    assert stamps == [2, 3, 4, 5, 6, 7, 8, 9, 10]
    assert (1, 'left frames older than the last pair') in unpaired
    assert [p.missing for p in released] == ['left'] * 5 + ['right'] * 4


def _arrivals(rng: np.random.Generator, frames: int) -> list[tuple[float, str, int, int]]:
    """Two streams' items as they might reach the triangulator: (arrival, side, stamp, id).

    Each camera sends frame k at about k * STEP, its tracker some frames behind the other
    one's, with silences (frames lost: a camera stopped), backlogs (frames sent late in a
    burst: a tracker that fell behind), duplicates, neighbours swapped, right stamps a
    little off the left's (within the tolerance), and sometimes a new sequence (a bag
    loop: the stamps start again 5 s back).
    """
    out = []
    loop_at = int(rng.integers(frames // 2, frames)) if rng.random() < 0.3 else frames
    for side in ('left', 'right'):
        lag = rng.uniform(0, 3) * STEP
        for k in range(frames):
            stamp = BASE + k * STEP if k < loop_at else BASE - 50 * STEP + (k - loop_at) * STEP
            if side == 'right':
                stamp += int(rng.integers(0, 500_000))
            out.append([k * STEP + lag, side, stamp])
        mine = out[-frames:]
        for _ in range(int(rng.integers(0, 4))):              # silences and backlogs
            start, length = int(rng.integers(0, frames)), int(rng.integers(2, 15))
            lost = rng.random() < 0.5
            for event in mine[start:start + length]:
                event[0] = float('inf') if lost else mine[min(start + length, frames - 1)][0]
        for i in range(frames - 1):
            if rng.random() < 0.05:                            # neighbours swapped
                mine[i][0], mine[i + 1][0] = mine[i + 1][0] + 1, mine[i][0]
        for event in list(mine):
            if rng.random() < 0.05:                            # sent twice
                out.append([event[0] + rng.uniform(0, 3) * STEP, side, event[2]])
    out = [e for e in out if np.isfinite(e[0])]
    order = sorted(range(len(out)), key=lambda i: (out[i][0], rng.random()))
    return [(out[i][0], out[i][1], out[i][2], n) for n, i in enumerate(order)]


@pytest.mark.parametrize('seed', range(40))
def test_pairer_releases_strictly_in_stamp_order_and_accounts_for_every_item(seed):
    rng = np.random.default_rng(seed)
    pairer = StampPairer(tolerance_ns=1_000_000, buffer_size=int(rng.integers(1, 12)),
                         camera_timeout_s=float(rng.choice([0.0, 0.25, 0.5])))
    arrivals = _arrivals(rng, frames=120)
    released, out_ids, dropped = [], [], {}
    for _, side, stamp, item in arrivals:
        outcome = pairer.add(side, stamp, item)
        if outcome.dropped:
            dropped[outcome.dropped] = dropped.get(outcome.dropped, 0) + 1
        for pair in _released(outcome):
            released.append(pair)
            out_ids += [i for i in (pair.left, pair.right) if i is not None]
    for before, after in zip(released, released[1:], strict=False):
        assert after.stamp_ns > before.stamp_ns or after.restarted, (before, after)
    assert len(out_ids) == len(set(out_ids))                     # nothing out twice
    counts = pairer.counters()
    assert dropped == {cause: counts[cause] for cause in ('late', 'duplicate', 'stale')
                       if counts[cause]}
    # Every item went out, was dropped (counted), or still waits in a buffer.
    waiting = pairer.buffered('left') + pairer.buffered('right')
    assert len(arrivals) == (len(out_ids) + counts['late'] + counts['duplicate']
                             + counts['stale'] + counts['unpaired'] + waiting)
    assert counts['pairs'] * 2 + counts['one_view'] == len(out_ids)


def test_pairer_refuses_bad_arguments():
    with pytest.raises(StereoMocapError, match='buffer_size'):
        StampPairer(buffer_size=0)
    with pytest.raises(StereoMocapError, match="side must be 'left' or 'right'"):
        StampPairer().add('middle', 0, None)


# ------------------------------------------------------------------------------ the hint gate


def test_recorded_stamps_pair_in_recording_order_with_a_stream_behind():
    # The right stream is recorded three frames behind the left, 2 ms late, and misses frame 4;
    # left frame 6 is recorded twice.
    left = [BASE + i * STEP for i in range(8)]
    order = []
    for i in range(8 + 3):
        if i < 8:
            order += [('left', left[i])] * (2 if i == 6 else 1)
        if 0 <= i - 3 != 4:
            order.append(('right', left[i - 3] + 2_000_000))
    recorded = pair_recorded_stamps(order, tolerance_ns=3_000_000)
    assert sorted(recorded.pairs) == [(a, a + 2_000_000) for a in left if a != left[4]]
    assert recorded.counts == {'left': 9, 'right': 7}
    assert (recorded.unpaired('left'), recorded.unpaired('right')) == (2, 0)
    assert recorded.closest_gap_ns == 2_000_000
    nothing = pair_recorded_stamps(order, tolerance_ns=1_000_000)
    assert nothing.pairs == () and nothing.closest_gap_ns == 2_000_000
    assert pair_recorded_stamps([('left', BASE)], 0).closest_gap_ns is None


def test_gate_releases_each_image_with_the_previous_images_hint():
    gate = HintGate(HintGateConfig(wait_s=0.05))
    gate.push(BASE, 'image0', now_s=0.0)
    (first,) = gate.release(0.0)
    assert first.item == 'image0' and first.hints is None and not first.timed_out
    gate.offer(BASE, _hints(10.0))                   # the hint computed from image 0
    gate.push(BASE + STEP, 'image1', now_s=0.1)
    (second,) = gate.release(0.1)
    assert second.hints.positions[0, 0] == 10.0
    assert second.hints.stamp_s == ns_to_seconds(BASE)    # stamped with its pair
    assert gate.timeouts == 0 and gate.waits == 0


def test_gate_waits_for_a_late_hint_then_goes_on_with_the_newest():
    gate = HintGate(HintGateConfig(wait_s=0.05))
    gate.push(BASE, 'image0', 0.0)
    gate.release(0.0)
    gate.push(BASE + STEP, 'image1', 0.10)
    assert gate.release(0.10) == [] and gate.deadline() == pytest.approx(0.15)
    gate.offer(BASE, _hints(10.0))                    # arrives within the wait
    (released,) = gate.release(0.12)
    assert released.hints.positions[0, 0] == 10.0 and released.waited_s == pytest.approx(0.02)
    # Image 2's hint (from image 1) never comes in time: after the wait it goes on with the
    # newest hint there is (here a late one for image 0 offered again: older hints are kept
    # until a newer one arrives) ...
    gate.push(BASE + 2 * STEP, 'image2', 0.20)
    assert gate.release(0.20) == []
    gate.offer(BASE, _hints(11.0))
    assert gate.release(0.24) == []
    (late,) = gate.release(0.25)
    assert late.timed_out and late.hints.positions[0, 0] == 11.0
    # ... and a hint is used once.
    gate.push(BASE + 3 * STEP, 'image3', 0.30)
    gate.offer(BASE + STEP, _hints(12.0))   # image 1's, late: older than image 2
    (next_one,) = gate.release(0.40)
    assert next_one.timed_out and next_one.hints.positions[0, 0] == 12.0
    assert gate.timeouts == 2 and gate.waits == 2      # image 3 was released past its wait


def test_gate_does_not_wait_for_a_backlog_or_a_silent_triangulator():
    gate = HintGate(HintGateConfig(wait_s=0.05, give_up_after=2))
    gate.push(BASE, 0, 0.0)
    gate.release(0.0)
    # Two images that arrived long ago (a backlog): their waits are over already.
    gate.push(BASE + STEP, 1, 0.0)
    gate.push(BASE + 2 * STEP, 2, 0.0)
    assert [r.item for r in gate.release(1.0)] == [1, 2]
    # No hint came for two waits in a row: images stop waiting ...
    gate.push(BASE + 3 * STEP, 3, 1.0)
    assert [r.item for r in gate.release(1.0)] == [3] and gate.deadline() is None
    # ... until a hint arrives again.
    gate.offer(BASE + 3 * STEP, _hints(1.0))
    gate.push(BASE + 4 * STEP, 4, 1.1)
    assert [r.item for r in gate.release(1.1)] == [4]
    gate.push(BASE + 5 * STEP, 5, 1.2)
    assert gate.release(1.2) == [] and gate.deadline() == pytest.approx(1.25)


def test_gate_restarts_when_the_stamps_go_back_and_ignores_old_hints():
    gate = HintGate(HintGateConfig(wait_s=0.05))
    gate.push(BASE, 'a', 0.0)
    gate.release(0.0)
    gate.push(BASE + STEP, 'b', 0.1)
    gate.push(1_000, 'new', 0.1)        # a queued restart: 'b' does not wait for its hint
    released = gate.release(0.1)
    assert [(r.item, r.restart, r.hints) for r in released] == [('b', False, None),
                                                                ('new', True, None)]
    gate.offer(BASE + STEP, _hints(3.0))        # for the old sequence: ignored
    assert gate.unknown_hints == 1
    gate.push(1_000 + STEP, 'new2', 0.2)
    assert gate.release(0.2) == []              # waits for the hint of 'new'
    # An image at or before the last one pushed (late, or sent twice) is dropped.
    assert not gate.push(1_000 + STEP, 'twice', 0.3) and not gate.push(1_000, 'late', 0.3)
    assert gate.pending == 1 and gate.order.dropped == 2 and gate.order.restarts == 1


def test_gate_without_waiting_is_the_pipelines():
    gate = HintGate(HintGateConfig(wait_s=0.0))
    gate.push(BASE, 0, 0.0)
    gate.release(0.0)
    gate.push(BASE + STEP, 1, 0.0)
    (released,) = gate.release(0.0)
    assert released.timed_out and released.hints is None and gate.deadline() is None


def test_gate_config_is_checked():
    with pytest.raises(StereoMocapError, match='wait_s'):
        HintGateConfig(wait_s=-1.0)
    with pytest.raises(StereoMocapError, match='give_up_after'):
        HintGateConfig(give_up_after=0)


# ------------------------------------------------------------------------------ hints' stamp


def test_hints_carry_their_stamp_and_velocity():
    hints = _hints(100.0, velocity=30.0, stamp_s=2.0)
    moved = hints.at(2.1)
    np.testing.assert_allclose(moved.positions, 103.0)
    assert moved.stamp_s == 2.1 and hints.at(2.0) is hints
    unstamped = _hints(100.0, velocity=30.0)
    assert unstamped.at(5.0) is unstamped
    assert unstamped.stamped(4.0).stamp_s == 4.0 and hints.stamped(4.0) is hints
    default = MarkerHints(np.zeros((NUM_JOINTS, 2)), np.zeros(NUM_JOINTS, np.uint8))
    assert np.isnan(default.stamp_s) and np.all(default.velocities == 0)
    with pytest.raises(StereoMocapError, match='velocities must have shape'):
        MarkerHints(np.zeros((NUM_JOINTS, 2)), np.zeros(NUM_JOINTS, np.uint8), 0.0,
                    np.zeros((3, 2)))


# ------------------------------------------------------------------------------ the person


def test_person_watch_sees_every_change_and_nothing_else():
    watch = PersonWatch()
    prior = Skeleton.from_height(1.75)
    person = PersonSkeleton(prior, 0, False)
    assert watch.changed(person)
    assert not watch.changed(PersonSkeleton(Skeleton.from_height(1.75), 0, False, stamp_ns=9))
    assert watch.changed(PersonSkeleton(prior, 1, False))
    assert watch.changed(PersonSkeleton(Skeleton.from_height(1.8), 1, False))
    assert watch.changed(PersonSkeleton(Skeleton.from_height(1.8), 1, True))
    watch.reset()
    assert watch.changed(PersonSkeleton(Skeleton.from_height(1.8), 1, True))


# ------------------------------------------------------------------------------ the pipeline


def test_pipeline_runs_the_graphs_per_frame_logic():
    from stereo_mocap.core.pipeline import StereoPipeline
    from stereo_mocap.core.scene.synthetic import SceneConfig, SyntheticStereoScene

    scene = SyntheticStereoScene(SceneConfig(motion='walk', duration_s=0.3))
    frames = [scene.frame(k) for k in range(scene.num_frames)]
    pipeline = StereoPipeline(scene.rig, (scene.world_from_left, scene.left_position))
    later = 5.0     # the first pass 5 s later than the scene's stamps, to go back from
    for frame in frames:
        out = pipeline.process(later + frame.truth.stamp_s, frame.left_image,
                               frame.right_image)
        # The solver measures on the person model's skeleton, the one owner of the bones.
        assert np.array_equal(pipeline.solver.skeleton.offsets,
                              pipeline.reconstructor.skeleton.offsets)
    assert out.reconstruction.initialised and pipeline.pairer.pairs == len(frames)
    # Each image went with the hints of the pair before it, none waited or came late.
    assert all(gate.timeouts == 0 and gate.waits == 0 for gate in pipeline.gates)
    # A late or duplicate pair is dropped, as in the graph: outputs stay monotonic.
    assert pipeline.process(later + frames[-1].truth.stamp_s, frames[-1].left_image,
                            frames[-1].right_image) is None
    assert pipeline.process(later + frames[1].truth.stamp_s, frames[1].left_image,
                            frames[1].right_image) is None
    assert pipeline.late_pairs == 2 and pipeline.pairer.restarts == 0
    # A jump back of more than 1 s starts everything again, as in the graph (no
    # reconstruction warning about the stamp: the reconstruction was reset before it saw it).
    again = pipeline.process(frames[0].truth.stamp_s, frames[0].left_image,
                             frames[0].right_image)
    assert pipeline.pairer.restarts == 1
    assert not any('not after the previous' in w for w in again.reconstruction.warnings)
    np.testing.assert_array_equal(again.reconstruction.states, np.asarray(
        StereoPipeline(scene.rig, (scene.world_from_left, scene.left_position)).process(
            frames[0].truth.stamp_s, frames[0].left_image, frames[0].right_image)
        .reconstruction.states))
