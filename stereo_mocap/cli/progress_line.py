"""One line of progress for the command-line tools: in place on a terminal, a few lines in a file.

On a terminal the line is redrawn with a carriage return, as a progress bar should be. On a
pipe or a file (``make demo | tee demo.log``, a CI log) carriage returns are not undone: the
hundreds of redraws of a run become one line of tens of kilobytes. There the line is written
out as a new line, at most every ``every_s`` seconds, and its last state at the end.
"""

import sys
import time
from typing import TextIO


class ProgressLine:
    """The progress of one task, shown on ``stream`` (standard output unless told)."""

    def __init__(self, stream: TextIO | None = None, every_s: float = 2.0):
        self.stream = stream if stream is not None else sys.stdout
        isatty = getattr(self.stream, 'isatty', None)
        #: True: redrawn in place (a terminal); False: new lines now and then.
        self.in_place = bool(isatty and isatty())
        self.every_s = every_s
        self._next_line_s = 0.0      # monotonic, s: when a new line may be written
        self._unwritten: str | None = None   # the last text a new line has not shown yet
        self._drawn = 0              # characters of the line drawn in place (0: none)

    def update(self, text: str) -> None:
        """Show ``text`` as the task's current state."""
        if self.in_place:
            # Padded, so a shorter text leaves nothing of the longer one before it.
            self.stream.write('\r' + text.ljust(self._drawn))
            self._drawn = len(text)
        elif time.monotonic() >= self._next_line_s:
            self.stream.write(text + '\n')
            self._next_line_s = time.monotonic() + self.every_s
            self._unwritten = None
        else:
            self._unwritten = text
        self.stream.flush()

    def finish(self, text: str | None = None) -> None:
        """End the line, with ``text`` as its last state (None: the last update).

        Anything printed afterwards starts on a line of its own.
        """
        if text is not None:
            self._next_line_s = 0.0
            self.update(text)
        elif self._unwritten is not None and not self.in_place:
            self.stream.write(self._unwritten + '\n')
        if self.in_place and self._drawn:
            self.stream.write('\n')
        self._drawn, self._unwritten, self._next_line_s = 0, None, 0.0
        self.stream.flush()
