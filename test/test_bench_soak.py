"""cli/bench_soak.py: the frame chain read from the nodes' shutdown lines."""

from types import SimpleNamespace

from stereo_mocap.cli import bench_soak

# The shutdown lines of a soak whose right tracker went deaf after a stall (run 7, shortened
# to what the chain reads): the triangulator went on from the left view alone.
_LOGS = {
    'source': '[INFO] [1.0] [stereo_source.summary]: 108005 stereo pairs published\n',
    'tracker_left': '[INFO] [1.0] [stereo.left.lk_tracker.hints]: 107278 images: 46895 '
                    'waited for their hint, 13614 went on without\n',
    'tracker_right': '[INFO] [1.0] [stereo.right.lk_tracker.hints]: 36001 images: 26392 '
                     'waited for their hint, 8552 went on without\n',
    'triangulator': (
        '[INFO] [1.0] [triangulator.cpu]: callback CPU: 5.96 ms per frame over 107099 frames '
        '(thread time)\n'
        '[INFO] [1.0] [triangulator]: 0 joints_2d still waiting at the stop, not '
        'reconstructed: for a partner (left 0, right 0), for camera_info (0)\n'
        '[INFO] [1.0] [triangulator.counters]: ERROR: pairs 36001, one_view 71098, unpaired 0, '
        'skipped 906, late 0, duplicate 0, stale 0, reset 0, silent.left 0, silent.right 1\n'),
    'solver': '[INFO] [1.0] [skeleton_solver.cpu]: callback CPU: 2.04 ms per frame over '
              '107099 frames (thread time)\n',
    'recorder': '[INFO] [1.0] [recorder]: bag b closed: 214198 messages (/skeleton/points: '
                '107099 (sequence 1-107099), /skeleton/joint_states: 107099 (sequence '
                '1-107099))\n',
}


def test_the_chain_counts_two_view_pairs_apart_from_one_view_frames():
    # The triangulator's CPU line counts every frame it reconstructed, one-view ones too:
    # the pairs come from its counters line, so the one-view frames are not lost in them.
    totals, counters = bench_soak.node_counts(_LOGS)
    assert totals[('triangulator', 'pairs reconstructed')] == 36001
    result = {'stalls': [(600.0, 603.0), (1200.0, 1203.0)],
              'watcher': SimpleNamespace(received=107062)}
    rows = bench_soak._drop_chain(result, totals, counters)
    triangulator = next(row for row in rows if row.startswith('| triangulator:'))
    assert '| 107099 (36001 pairs, 71098 one view) | 906 |' in triangulator
    assert 'of the 143279 joints_2d tracked, 179 made no pair' in triangulator
    assert counters[('triangulator', 'frames skipped between pairs')] == 906
