"""Path confinement: the one rule for every path read from a manifest or scene manifest.

Manifests and scene manifests are untrusted: build output directories are
shared and cached, so anyone who can write one file there could otherwise make
leanbake open, hash or delete any file the user can reach.  Every path read
from such a file goes through this module.

* **Output paths** (a texture's or shader's ``path``, a scene manifest's
  ``outputs[].manifest``, ``outputs[].files`` and ``outputs[].textures[].path``):
  :func:`confine` accepts a relative ``/``-separated path with no ``..``
  component, no backslash and no NUL, that, resolved with symlinks followed,
  stays inside the directory it is relative to (the manifest's own directory)
  and inside ``root`` (OUTDIR for ``build``, ``check`` of a directory and
  ``--prune``).  Anything else raises :class:`PathRefused`; the file is never
  opened, hashed or deleted.
* **Source paths** (``source.path``, a mixture's linked layer manifests) may
  legitimately point outside; they are only ever read, never deleted, and only
  when :func:`regular_source` finds a regular file (not a FIFO, device,
  directory, or a ``/proc`` or ``/sys`` entry).
* **Deleting** goes through :func:`remove_output` alone: only a regular file,
  reached from ``root`` through real directories (never a symlink), is
  unlinked.
* **Opening** for reading goes through :func:`leanbake.fileio.open_regular`,
  which never blocks on a FIFO and refuses anything but a regular file.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path, PurePosixPath

from leanbake.errors import BadInput
from leanbake.fileio import NotRealDirectory, _file_type, open_dir_within

#: Pseudo file systems whose "regular files" are not data (e.g. /proc/self/pagemap).
PSEUDO_ROOTS = ("/proc", "/sys")


class PathRefused(BadInput):
    """A path read from a file breaks the confinement rule; ``reason`` says how.

    Parameters
    ----------
    path : str
        The path as read.
    reason : str
        Why it is refused (one phrase).
    """

    def __init__(self, path: str, reason: str):
        super().__init__(f"{path}: path refused: {reason}")
        self.path = path
        self.reason = reason


def _within(path: Path, top: Path) -> bool:
    return path == top or top in path.parents


def check_relative(rel) -> PurePosixPath:
    """The parts of a relative output path, or PathRefused saying why it is not one.

    Parameters
    ----------
    rel : object
        The value read from the file (must be a non-empty ``str``).

    Returns
    -------
    PurePosixPath
        ``rel`` as a posix path (no ``.`` parts, no trailing ``/``).
    """
    if not isinstance(rel, str) or not rel:
        raise PathRefused(repr(rel), "not a non-empty string")
    if "\0" in rel:
        raise PathRefused(repr(rel), "contains a NUL byte")
    if "\\" in rel:
        raise PathRefused(rel, "contains a backslash; paths are '/'-separated")
    if rel.startswith("/"):
        raise PathRefused(rel, "is absolute; it must be relative to its manifest")
    p = PurePosixPath(rel)
    if ".." in p.parts:
        raise PathRefused(rel, "contains '..'; it must stay inside its manifest's directory")
    if not p.parts:
        raise PathRefused(rel, "names no file")
    return p


def confine(base_dir, rel, root=None) -> Path:
    """Resolve an output path read from a manifest, or refuse it.

    Parameters
    ----------
    base_dir : path-like
        The directory ``rel`` is relative to: the manifest's own directory
        (OUTDIR for a scene manifest).
    rel : str
        The path as read from the file.
    root : path-like, optional
        A directory the result must also stay inside (OUTDIR for build,
        check of a directory and prune).

    Returns
    -------
    Path
        ``base_dir / rel``, unresolved (so messages show what the manifest
        says); its resolved form, symlinks followed, is inside ``base_dir``
        and ``root``.

    Raises
    ------
    PathRefused
        The path is not relative, has a ``..`` part, or resolves outside.
    """
    parts = check_relative(rel)
    base = Path(base_dir)
    joined = base.joinpath(*parts.parts)
    try:
        real = joined.resolve()
        tops = [base.resolve()] + ([Path(root).resolve()] if root is not None else [])
    except (OSError, RuntimeError) as e:  # symlink loop
        raise PathRefused(rel, f"cannot be resolved: {getattr(e, 'strerror', None) or e}") from None
    for top in tops:
        if not _within(real, top):
            raise PathRefused(rel, f"resolves to {real}, outside {top}")
    return joined


def _pseudo(real: Path, st: os.stat_result) -> bool:
    for top in PSEUDO_ROOTS:
        if _within(real, Path(top)):
            return True
        try:
            if os.stat(top).st_dev == st.st_dev:
                return True
        except OSError:
            pass
    return False


def file_kind(st: os.stat_result) -> str:
    """A phrase for a file's type: 'a directory', 'a FIFO (named pipe)', 'a symlink', ... .

    Parameters
    ----------
    st : os.stat_result
        From ``os.lstat`` (symlinks are named) or ``os.stat``.

    Returns
    -------
    str
    """
    if stat.S_ISLNK(st.st_mode):
        return "a symlink"
    return _file_type(st.st_mode) or "a regular file"


def regular_source(path) -> str | None:
    """Why ``path`` may not be read as data (None: it is a readable regular file).

    Used for paths that may point anywhere but are only read: a manifest's
    ``source.path`` and a mixture's linked layer manifests.

    Parameters
    ----------
    path : str or Path
        The path (symlinks are followed).

    Returns
    -------
    str or None
        ``"missing"`` when nothing is there, a sentence for a FIFO, device,
        directory or a ``/proc`` or ``/sys`` entry, else None.
    """
    try:
        st = os.stat(path)
        real = Path(path).resolve()
    except FileNotFoundError:
        return "missing"
    except (OSError, ValueError, RuntimeError) as e:
        return f"cannot be read: {getattr(e, 'strerror', None) or e}"
    if not stat.S_ISREG(st.st_mode):
        return f"is {file_kind(st)}, not a regular file"
    if _pseudo(real, st):
        return f"is a pseudo-file ({real}), not data"
    return None


def remove_output(root, rel) -> bool:
    """Delete the regular file ``root/rel``; the only way leanbake deletes a file.

    The path is walked from ``root`` one directory at a time with
    ``O_NOFOLLOW``, so neither a symlinked directory nor a symlink in place of
    the file can redirect the deletion, even if it is swapped in meanwhile.

    Parameters
    ----------
    root : path-like
        The output directory.
    rel : str
        A relative path read from a manifest or scene manifest.

    Returns
    -------
    bool
        True when the file was removed, False when it was already gone.

    Raises
    ------
    PathRefused
        ``rel`` breaks the rule, goes through a symlink, or names a
        directory, symlink or any other non-regular file.
    """
    parts = check_relative(rel).parts
    try:
        dfd = open_dir_within(root, parts[:-1])
    except NotRealDirectory as e:
        raise PathRefused(rel, f"{e.part} is a symlink or not a directory") from None
    if dfd is None:
        return False
    try:
        try:
            st = os.stat(parts[-1], dir_fd=dfd, follow_symlinks=False)
        except FileNotFoundError:
            return False
        if not stat.S_ISREG(st.st_mode):
            raise PathRefused(rel, f"is {file_kind(st)}; only regular files are removed")
        os.unlink(parts[-1], dir_fd=dfd)
        return True
    finally:
        os.close(dfd)
