"""cli/progress_line.py: redrawn on a terminal, written as a few lines in a file."""

import io

from stereo_mocap.cli.progress_line import ProgressLine


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_on_a_terminal_the_line_is_redrawn_in_place_and_padded():
    stream = _Terminal()
    line = ProgressLine(stream)
    assert line.in_place
    line.update('10 frames')
    line.update('9 done')          # shorter: padded over the longer text before it
    line.finish()
    print('next', file=stream)
    assert stream.getvalue() == '\r10 frames\r9 done   \nnext\n'


def test_in_a_file_the_line_is_new_lines_now_and_then_and_the_last_state_at_the_end():
    stream = io.StringIO()
    line = ProgressLine(stream, every_s=3600.0)
    assert not line.in_place
    for k in range(1, 301):
        line.update(f'{k}/300 frames')
    line.finish()
    assert stream.getvalue() == '1/300 frames\n300/300 frames\n'
    assert '\r' not in stream.getvalue()


def test_finish_with_a_text_writes_it_and_nothing_drawn_writes_nothing():
    stream = io.StringIO()
    line = ProgressLine(stream, every_s=3600.0)
    line.finish()
    assert stream.getvalue() == ''
    line.update('running')
    line.update('still running')   # within every_s: not written yet ...
    line.finish('done')            # ... and replaced by the final state
    assert stream.getvalue() == 'running\ndone\n'
    terminal = _Terminal()
    ProgressLine(terminal).finish()
    assert terminal.getvalue() == ''
