"""Progress output that cannot kill a run: ``sys.stdout``/``sys.stderr`` wrapped so that a write
to a closed pipe or a lost terminal (``| tee`` killed by the same Ctrl-C, ``| head`` done, an
ssh session gone) silences that stream instead of raising ``BrokenPipeError`` mid-loop, where
it would skip the checkpoint and the collectors' shutdown and leave the process hanging."""

from __future__ import annotations

import os
import sys


class SafeStream:
    """A text stream whose ``write``/``flush`` never raise ``OSError``: after the first
    failure its file descriptor points at ``/dev/null`` and output is dropped."""

    def __init__(self, stream):
        self._stream = stream
        self.broken = False

    def write(self, text: str) -> int:
        if not self.broken:
            try:
                return self._stream.write(text)
            except OSError:
                self._silence()
        return len(text)

    def flush(self) -> None:
        if not self.broken:
            try:
                self._stream.flush()
            except OSError:
                self._silence()

    def _silence(self) -> None:
        """Points the stream's descriptor at ``/dev/null``, so that what is still buffered,
        and the interpreter's last flush at exit, go nowhere instead of failing again."""
        self.broken = True
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self._stream.fileno())
            os.close(devnull)
        except (OSError, ValueError, AttributeError):  # no descriptor (a test's capture)
            pass

    def __getattr__(self, name):
        return getattr(self._stream, name)


def protect_output() -> None:
    """Wraps ``sys.stdout`` and ``sys.stderr`` in :class:`SafeStream` (once); call it before a
    progress bar takes ``sys.stderr``."""
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name)
        if stream is not None and not isinstance(stream, SafeStream):
            setattr(sys, name, SafeStream(stream))
