"""Progress on stderr: one line per step, or a single updating line on a terminal.

Quiet (``--quiet``) prints nothing.  With ``--json`` every line is one JSON
object (:class:`Progress` ``json_lines``): ``{"elapsed_s", "item", "total",
"step"}`` for a step, ``{"elapsed_s", "message"}`` for a line that stays.
Results never go here; they go to stdout (as JSON with ``--json``).
"""

from __future__ import annotations

import json
import sys
import threading
import time


class Progress:
    """Reports named steps of long work, with elapsed seconds.

    ``total``: the number of items (inputs, assets) when known, shown as
    ``[i/total]``; call :meth:`advance` when one item is done.  Thread-safe.

    Parameters
    ----------
    quiet : bool
        Print nothing (``--quiet``).
    stream : file, optional
        Where lines go (default stderr); on a terminal each step overwrites the last.
    total : int, optional
        Items in all.
    json_lines : bool
        One JSON object per line (``--json``), never an updating line.
    """

    def __init__(self, quiet: bool = False, stream=None, total: int | None = None,
                 json_lines: bool = False) -> None:
        self.quiet, self.json_lines = quiet, json_lines
        self.stream = stream if stream is not None else sys.stderr
        self.total = total
        self.done = 0
        self.start = time.monotonic()
        self._lock = threading.Lock()
        self._tty = not json_lines and bool(getattr(self.stream, "isatty", lambda: False)())

    def _json(self, **fields) -> str:
        """One ``--json`` record: ``{"elapsed_s", **fields}`` as a JSON line (no newline)."""
        return json.dumps({"elapsed_s": round(time.monotonic() - self.start, 3), **fields})

    def _stay(self, line: str) -> None:
        """Write ``line`` so that it stays (on a terminal: over the updating step line); lock held."""
        self.stream.write(("\r\x1b[K" if self._tty else "") + line + "\n")
        self.stream.flush()

    def _prefix(self) -> str:
        count = f"[{min(self.done + 1, self.total)}/{self.total}] " if self.total else ""
        return f"leanbake {time.monotonic() - self.start:6.1f}s {count}"

    def step(self, text: str) -> None:
        """One progress line: elapsed seconds, ``[i/total]`` and ``text``.

        Parameters
        ----------
        text : str
            The step.

        Returns
        -------
        None
        """
        if self.quiet:
            return
        with self._lock:
            if self.json_lines:
                count = {"item": min(self.done + 1, self.total), "total": self.total} if self.total else {}
                self.stream.write(self._json(**count, step=text) + "\n")
                self.stream.flush()
                return
            line = self._prefix() + text
            if self._tty:
                self.stream.write("\r\x1b[K" + line[:200])
            else:
                self.stream.write(line + "\n")
            self.stream.flush()

    def advance(self, text: str = "") -> None:
        """Count one item done, then print ``text`` as a step if given.

        Parameters
        ----------
        text : str
            The step, or empty.

        Returns
        -------
        None
        """
        with self._lock:
            self.done += 1
        if text:
            self.step(text)

    def message(self, text: str) -> None:
        """A line that stays (warnings, summaries), even on a terminal.

        Parameters
        ----------
        text : str
            The line.

        Returns
        -------
        None
        """
        if self.quiet:
            return
        with self._lock:
            self._stay(self._json(message=text) if self.json_lines else text)

    def warning(self, text: str) -> None:
        """A warning: shown even with ``quiet``, as ``leanbake: warning: TEXT``, or with
        ``json_lines`` as one JSON object ``{"elapsed_s", "warning": TEXT}``.

        Parameters
        ----------
        text : str
            The warning, without the ``leanbake: warning:`` prefix.

        Returns
        -------
        None
        """
        with self._lock:
            self._stay(self._json(warning=text) if self.json_lines else f"leanbake: warning: {text}")

    def finish(self) -> None:
        """Clear the last step line on a terminal.

        Returns
        -------
        None
        """
        if not self.quiet and self._tty:
            with self._lock:
                self.stream.write("\r\x1b[K")
                self.stream.flush()
