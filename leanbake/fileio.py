"""Safe output: every file is written to a temporary name and renamed into place.

An :class:`OutputSet` stages all files of one bake in the output directory
under hidden temporary names.  Only when every file is complete does
:meth:`OutputSet.commit` rename them into place (the manifest last), so a
failed or interrupted bake leaves the earlier outputs untouched and no
partial files behind.
"""

from __future__ import annotations

import hashlib
import os
import signal
import tempfile
import threading
from pathlib import Path

from leanbake.errors import OutputError


def sha256_file(path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def ensure_dir(path) -> Path:
    """Create ``path`` (and parents) or fail with one clear line."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{path}: cannot create output directory: {e.strerror or e}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: output directory is not writable")
    return path


class OutputSet:
    """Files staged for one atomic-as-possible commit.

    Use as a context manager; :meth:`stage` returns a temporary path in the
    target's directory to write to.  Leaving the block with an exception
    removes every temporary file.
    """

    def __init__(self) -> None:
        self._staged: list[tuple[str, Path]] = []

    def stage(self, target) -> str:
        target = Path(target)
        ensure_dir(target.parent)
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp" + target.suffix,
                                       dir=target.parent)
        except OSError as e:
            raise OutputError(f"{target.parent}: cannot write: {e.strerror or e}") from None
        os.close(fd)
        self._staged.append((tmp, target))
        return tmp

    def write_text(self, target, text: str) -> None:
        tmp = self.stage(target)
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)

    def commit(self) -> None:
        """Rename every staged file into place, in the order staged.

        SIGINT and SIGTERM are held back during the renames, so an
        interruption cannot leave a mix of old and new outputs; it takes
        effect right after.
        """
        held = {signal.SIGINT, signal.SIGTERM}
        main = threading.current_thread() is threading.main_thread()
        if main:
            signal.pthread_sigmask(signal.SIG_BLOCK, held)
        try:
            for tmp, target in self._staged:
                try:
                    os.chmod(tmp, 0o644)
                    os.replace(tmp, target)
                except OSError as e:
                    raise OutputError(f"{target}: cannot write: {e.strerror or e}") from None
            self._staged.clear()
        finally:
            if main:
                signal.pthread_sigmask(signal.SIG_UNBLOCK, held)

    def abort(self) -> None:
        for tmp, _ in self._staged:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
        self._staged.clear()

    def __enter__(self) -> "OutputSet":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()
