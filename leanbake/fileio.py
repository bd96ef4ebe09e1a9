"""Safe input and output: regular files in, staged files renamed into place out, one writer per directory.

* **Output sets.** An :class:`OutputSet` stages all files of one bake in the
  output directory under hidden temporary names (see :func:`is_temp_name`).
  Only when every file is complete does :meth:`OutputSet.commit` rename them
  into place (the manifest last), so a failed or interrupted bake leaves the
  earlier outputs untouched and no partial files behind.  While a process
  stages a file it holds a shared ``flock`` on it, so a temporary file that
  nobody holds is *stale* (its writer was killed) and
  :func:`remove_stale_temps` may delete it.
* **The output lock.** :func:`output_lock` takes an exclusive advisory lock
  (``fcntl.flock``) on ``OUTDIR/.leanbake.lock``, so two builds into one
  directory never interleave.
* **Inputs.** :func:`require_regular_file` refuses, before anything opens
  it, a path that is not a regular file (a FIFO would block forever, a device
  would never end); :func:`open_regular` opens one without that risk.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import os
import re
import signal
import stat
import tempfile
import threading
from pathlib import Path

from leanbake.errors import INTERRUPT_SIGNALS, BadInput, LeanbakeError, OutputError

#: The advisory lock file of an output directory (never a temporary file, never an output).
LOCK_NAME = ".leanbake.lock"

#: Where Linux names a process's open descriptors (see :func:`fd_name`).
_FD_DIR = "/proc/self/fd"


def fd_name(fd: int) -> str:
    """The name of this process's open descriptor ``fd``, ``/proc/self/fd/N``.

    A path through it reaches the file or directory the descriptor holds, wherever its own
    path now leads and whatever bytes that path has: it is how a file is handed to a
    library that takes only a UTF-8 name (OpenImageIO), and how a directory reached with
    :func:`open_dir_within` is written through.

    Parameters
    ----------
    fd : int
        An open descriptor of this process.

    Returns
    -------
    str
        Its name under ``/proc/self/fd``.
    """
    return f"{_FD_DIR}/{fd}"

#: Names :meth:`OutputSet.stage` gives the temporary file of a target ``T``:
#: ``.T.XXXXXXXX.tmp.EXT``, with ``XXXXXXXX`` the 8 characters of
#: ``tempfile.mkstemp`` and ``.EXT`` the target's own suffix (``T``'s last
#: ``.suffix``, empty when it has none).
_TEMP_RE = re.compile(r"\.(?P<target>.+)\.[a-z0-9_]{8}\.tmp(?P<ext>(?:\.[^./]*)?)")

#: File types other than regular files, as named in messages.
_FILE_TYPES = ((stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
               (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"),
               (stat.S_ISDIR, "a directory"))


def is_temp_name(name: str) -> bool:
    """Whether a file name is one leanbake gives its temporary (staged) files.

    Parameters
    ----------
    name : str
        A base name (no directory part).

    Returns
    -------
    bool
        True for ``.T.XXXXXXXX.tmp.EXT`` where ``.EXT`` is the last suffix of
        ``T`` (``.exr``, ``.dds``, ``.json``); the lock file and every output
        name are False.
    """
    m = _TEMP_RE.fullmatch(name)
    return bool(m) and Path(m["target"]).suffix == m["ext"]


def _file_type(mode: int) -> str | None:
    """What a stat mode is when it is not a regular file (None: it is one)."""
    if stat.S_ISREG(mode):
        return None
    return next((what for test, what in _FILE_TYPES if test(mode)), "not a regular file")


def require_regular_file(path, what: str = "") -> Path:
    """``path`` when it is (or is a symlink to) a regular file; BadInput in one line otherwise.

    Nothing is opened, so a FIFO or a device cannot block or be read.

    Parameters
    ----------
    path : str or Path
    what : str
        What the file is for, for the message (e.g. ``"scene file"``).

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    BadInput
        ``PATH: no such file``, ``PATH: is a directory...`` or ``PATH: is a FIFO
        (named pipe), not a regular file...``.
    """
    path = Path(path)
    label = f"{what} " if what else ""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise BadInput(f"{path}: no such {label or 'file'}".rstrip()) from None
    except OSError as e:
        raise BadInput(f"{path}: cannot read: {e.strerror or e}") from None
    except ValueError:  # a NUL byte: no file can have the name
        raise BadInput(f"{str(path)!r}: not a file name (it holds a NUL byte)") from None
    kind = _file_type(mode)
    if kind is not None:
        raise BadInput(f"{path}: is {kind}, not a regular file; leanbake reads only regular files")
    return path


def open_regular(path, what: str = ""):
    """Open a regular file for binary reading, refusing anything else without blocking.

    The path is checked with :func:`require_regular_file`, then opened with
    ``O_NONBLOCK`` (so a file swapped for a FIFO in between cannot block) and
    checked again on the open descriptor.  Returns a binary file object.

    Parameters
    ----------
    path : str or Path
        The file.
    what : str
        What the file is for, for the message.

    Returns
    -------
    io.BufferedReader
        Open for blocking binary reads; the caller closes it.
    """
    path = require_regular_file(path, what)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as e:
        raise BadInput(f"{path}: cannot read: {e.strerror or e}") from None
    kind = _file_type(os.fstat(fd).st_mode)
    if kind is not None:
        os.close(fd)
        raise BadInput(f"{path}: is {kind}, not a regular file; leanbake reads only regular files")
    os.set_blocking(fd, True)
    return os.fdopen(fd, "rb")


def base_name_problem(name: str) -> str | None:
    """Why ``name`` cannot be an output base name (None: it can).

    A base name names files inside the output directory: not empty, not
    ``.``/``..``, no ``/``, ``\\`` or NUL, and not hidden (a leading ``.``).

    Parameters
    ----------
    name : str
        The proposed base name.

    Returns
    -------
    str or None
        The reason, worded to follow the name in a message.
    """
    if not name:
        return "is empty"
    if "/" in name or "\\" in name or "\0" in name:
        return "contains a path separator; give a base name, and choose the directory with -o"
    if name.startswith("."):
        return "starts with '.'; give a base name, and choose the directory with -o"
    return None


def pwrite_all(fd: int, data, offset: int) -> None:
    """Write every byte of ``data`` at ``offset`` of ``fd`` (``os.pwrite`` may write fewer).

    Parameters
    ----------
    fd : int
        An open file descriptor.
    data : bytes-like
        The bytes.
    offset : int
        Where they go in the file.

    Returns
    -------
    None
        OSError as ``os.pwrite`` raises it (no space left on device ...).
    """
    data = memoryview(data).cast("B")
    while len(data):
        n = os.pwrite(fd, data, offset)
        data, offset = data[n:], offset + n


def finish_sha256(fd: int, sha, start: int, size: int) -> str:
    """Hex sha256 of a file of ``size`` bytes whose bytes before ``start`` are already in ``sha``:
    the rest is read back from ``fd`` (the stream writers hash what they write in file order).

    Parameters
    ----------
    fd : int
        The file, open for reading.
    sha : hashlib object
        sha256 of bytes 0 .. start (copied, not changed).
    start, size : int
        Byte offsets.

    Returns
    -------
    str
        64 lowercase hex digits; OSError when the file is shorter than ``size``.
    """
    sha = sha.copy()
    while start < size:
        chunk = os.pread(fd, min(1 << 22, size - start), start)
        if not chunk:
            raise OSError("file shorter than written")
        sha.update(chunk)
        start += len(chunk)
    return sha.hexdigest()


#: renameat2's flag that swaps two names atomically (Linux 3.15+; ext4, xfs, btrfs, tmpfs).
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100
_renameat2 = None


def _exchange(src: str, dst: str) -> bool:
    """Swap the names ``src`` and ``dst`` atomically (renameat2 RENAME_EXCHANGE); False where
    the C library or the file system cannot."""
    import ctypes   # here: only a commit over an existing file needs it

    global _renameat2
    if _renameat2 is None:
        fn = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
        if fn is not None:
            fn.argtypes = (ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint)
            fn.restype = ctypes.c_int
        _renameat2 = fn or False
    if not _renameat2:
        return False
    if _renameat2(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EPERM):
        return False
    raise OSError(err, os.strerror(err), dst)


def replace_file(src, dst) -> None:
    """``os.replace(src, dst)`` for a new regular file ``src``, without the flush of ``src`` that
    ext4 starts when a rename replaces an existing file.

    ext4 (its default ``auto_da_alloc``) writes a file's delayed blocks out at once when a
    rename or a truncation replaces another file's contents, so re-baking into the same
    directory paid for writing every output to disk during the bake (0.3 to 1.0 s of a
    4096² bake, measured).  So when ``dst`` exists and is a regular file or a symbolic
    link, the two names are exchanged atomically (``dst`` always names a complete file) and
    the old file, now named ``src``, is unlinked; otherwise, or where the exchange is not
    supported, ``os.replace``.  A process killed between the exchange and the unlink leaves
    the old file under its temporary name, where :func:`remove_stale_temps` finds it.

    Parameters
    ----------
    src, dst : str or Path
        Both in one directory; ``src`` a regular file.

    Returns
    -------
    None
        OSError as the rename raises it.
    """
    src, dst = os.fspath(src), os.fspath(dst)
    try:
        mode = os.lstat(dst).st_mode
    except FileNotFoundError:
        mode = None
    if mode is not None and (stat.S_ISREG(mode) or stat.S_ISLNK(mode)) and _exchange(src, dst):
        with contextlib.suppress(OSError):   # dst is complete; an old file left is a stale temporary
            os.unlink(src)
        return
    os.replace(src, dst)


def unreplaceable(path) -> str | None:
    """Why a new file may not be renamed onto ``path`` (None: nothing there, a regular file or a
    symlink, which is replaced, never followed).

    A directory cannot be, and a FIFO or device is not leanbake's to replace (``-o /dev/full``).

    Parameters
    ----------
    path : str or Path
        A target.

    Returns
    -------
    str or None
        ``"is a FIFO (named pipe), not a regular file"`` and the like.
    """
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return None
    if stat.S_ISREG(mode) or stat.S_ISLNK(mode):
        return None
    return f"is {_file_type(mode) or 'not a regular file'}, not a regular file"


def sha256_file(path) -> str:
    """Hex sha256 of a file's bytes; only a regular file is read (a FIFO raises BadInput).

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    str
        64 lowercase hex digits.
    """
    h = hashlib.sha256()
    with open_regular(path) as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class NotRealDirectory(Exception):
    """A component of a path walked by :func:`open_dir_within` is a symlink or not a directory.

    Parameters
    ----------
    part : str
        That component.
    """

    def __init__(self, part: str) -> None:
        super().__init__(part)
        self.part = part


def open_dir_within(root, parts, *, create: bool = False) -> int | None:
    """A descriptor of the directory ``root/parts...``, reached from ``root`` through real directories.

    Each component is opened relative to the one before with ``O_NOFOLLOW``, so no
    symlink, whether there before or swapped in meanwhile, can lead the walk out of
    ``root``; what is then done through the descriptor stays in that directory.
    ``root`` itself may be a symlink (the user named it).

    Parameters
    ----------
    root : path-like
        The directory to start from.
    parts : sequence of str
        Components below ``root`` (no ``..``: callers check paths first).
    create : bool
        Make missing components (mode 0o777 less the umask).

    Returns
    -------
    int or None
        An ``O_DIRECTORY`` descriptor (the caller closes it); None when a component is
        missing and ``create`` is false.

    Raises
    ------
    NotRealDirectory
        A component is a symlink or not a directory.
    OSError
        ``root`` cannot be opened, or a component cannot be made.
    """
    flags = os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC
    dfd = os.open(root, flags)
    try:
        for part in parts:
            if create:
                with contextlib.suppress(FileExistsError):
                    os.mkdir(part, dir_fd=dfd)
            try:
                nfd = os.open(part, flags | os.O_NOFOLLOW, dir_fd=dfd)
            except FileNotFoundError:
                if create:
                    raise
                os.close(dfd)
                return None
            except OSError as e:
                if e.errno in (errno.ELOOP, errno.ENOTDIR):
                    raise NotRealDirectory(part) from None
                raise
            os.close(dfd)
            dfd = nfd
    except BaseException:
        os.close(dfd)
        raise
    return dfd


def _parts_below(root: Path, path: Path) -> tuple[str, ...]:
    """``path``'s components below ``root`` (lexically); OutputError when it is not below it."""
    try:
        rel = path.relative_to(root)
    except ValueError:
        raise OutputError(f"{path}: outside the output directory {root}; not written") from None
    if ".." in rel.parts:
        raise OutputError(f"{path}: has a '..' component below {root}; not written")
    return rel.parts


def _open_output_dir(root: Path, path: Path) -> int:
    """:func:`open_dir_within` ``root`` of ``path``, creating both (``root`` as named, symlinks
    followed: the caller chose it), with one-line OutputErrors."""
    try:
        root.mkdir(parents=True, exist_ok=True)
        return open_dir_within(root, _parts_below(root, path), create=True)
    except NotRealDirectory as e:
        raise OutputError(f"{path}: {e.part} is a symlink or not a directory; outputs are written "
                          f"only through real directories of {root}") from None
    except OSError as e:
        raise OutputError(f"{path}: cannot create output directory: {e.strerror or e}") from None


def ensure_dir(path, root=None) -> Path:
    """Create ``path`` (and parents) or fail with one clear line.

    Parameters
    ----------
    path : str or Path
        The directory.
    root : str or Path, optional
        A directory ``path`` must lie in, reached from it through real directories
        only (:func:`open_dir_within`): a scene build's OUTDIR.

    Returns
    -------
    Path
        ``path``, existing and writable; OutputError otherwise.
    """
    path = Path(path)
    if root is not None:
        fd = _open_output_dir(Path(root), path)
        where = fd_name(fd)
        try:
            writable = os.access(where, os.W_OK | os.X_OK)
        finally:
            os.close(fd)
        if not writable:
            raise OutputError(f"{path}: output directory is not writable")
        return path
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{path}: cannot create output directory: {e.strerror or e}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: output directory is not writable")
    return path


#: Signals held back while files are created and recorded, or renamed into place.
HELD_SIGNALS = frozenset(INTERRUPT_SIGNALS)

#: Nesting depth of :func:`signals_held` in the main thread (only the outermost block acts).
_held_depth = 0


def _deliver(signum: int) -> None:
    """Send ``signum`` to this process again, now that its handler is back (after a held block)."""
    signal.raise_signal(signum)


@contextlib.contextmanager
def signals_held():
    """Hold the interrupt signals (:data:`HELD_SIGNALS`) back (in the main thread; a no-op
    elsewhere) until the block ends.

    An interrupt that arrives meanwhile takes effect right after the block.
    Two things hold it back, because blocking alone is not enough:

    * the signals are blocked in the main thread (``pthread_sigmask``), and
    * their Python handlers are replaced, for the block, by one that only
      records the signal.  Python runs handlers in the main thread whichever
      thread the kernel delivered the signal to, so a SIGTERM sent to the
      process while the main thread blocks it is still *handled* there, at
      the next bytecode, when another thread (an OpenImageIO or OpenEXR
      worker, a thread pool) took the delivery.  Without the swap that
      handler could raise between ``mkstemp`` creating a file and the file
      being recorded for cleanup.

    When the outermost block ends the handlers are restored, the signals
    unblocked, and every recorded signal is raised again, once.

    Yields
    ------
    None
    """
    global _held_depth
    main = threading.current_thread() is threading.main_thread()
    if not main or _held_depth:  # another thread (Python never runs handlers there), or nested
        if main:
            _held_depth += 1
        try:
            yield
        finally:
            if main:
                _held_depth -= 1
        return
    caught: list[int] = []

    def record(signum, frame):
        caught.append(signum)

    previous = {}
    blocked = False
    _held_depth = 1
    try:
        for sig in sorted(HELD_SIGNALS):  # a handler that runs from here on only records
            handler = signal.getsignal(sig)
            if handler is not None:  # None: installed outside Python; leave it alone
                previous[sig] = signal.signal(sig, record)
        signal.pthread_sigmask(signal.SIG_BLOCK, HELD_SIGNALS)
        blocked = True
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        _held_depth = 0  # before the unblock: a pending signal's handler may raise there
        try:
            if blocked:
                signal.pthread_sigmask(signal.SIG_UNBLOCK, HELD_SIGNALS)  # pending ones reach the real handlers
        finally:
            for sig in dict.fromkeys(caught):
                _deliver(sig)


def write_probe(path, size: int = 1 << 20) -> str | None:
    """Why writing to ``path`` fails, found by appending up to ``size`` bytes (then truncating back).

    For writers that report only that a write failed (OpenImageIO): returns
    the operating system's message, e.g. "No space left on device", or None
    when appending works.

    Parameters
    ----------
    path : str or Path
        An existing file (not followed if a symlink).
    size : int
        Bytes to try to append.

    Returns
    -------
    str or None
    """
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError as e:
        return e.strerror or str(e)
    end = os.fstat(fd).st_size
    try:
        chunk = bytes(64 << 10)
        written = 0
        while written < size:
            written += os.write(fd, chunk)
        return None
    except OSError as e:
        return e.strerror or str(e)
    finally:
        try:
            os.ftruncate(fd, end)
        except OSError:
            pass
        os.close(fd)


def _is_held(path) -> bool:
    """Whether some process holds a lock on the file (a live staged file)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return True  # cannot tell: leave it
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except OSError:
        return True
    finally:
        os.close(fd)


def stale_temps(outdir) -> list[Path]:
    """Temporary files under ``outdir`` that no live process is writing, sorted.

    Only regular files (never symlinks or directories) whose names pass
    :func:`is_temp_name`, found without following symlinked directories, so
    every one is inside ``outdir``.  A file a live writer holds (see
    :class:`OutputSet`) is not stale.

    Parameters
    ----------
    outdir : str or Path
        The output directory.

    Returns
    -------
    list of Path
    """
    found = []
    for root, dirs, files in os.walk(outdir):  # never follows symlinked directories
        dirs.sort()
        for name in sorted(files):
            if not is_temp_name(name):
                continue
            p = Path(root) / name
            try:
                regular = stat.S_ISREG(os.lstat(p).st_mode)
            except OSError:
                continue
            if regular and not _is_held(p):
                found.append(p)
    return found


def remove_stale_temps(outdir) -> list[Path]:
    """Delete :func:`stale_temps` of ``outdir`` (left by killed writers); returns those removed.

    Parameters
    ----------
    outdir : str or Path
        The output directory.

    Returns
    -------
    list of Path
        The files removed; OutputError if one cannot be.
    """
    removed = []
    for p in stale_temps(outdir):
        try:
            os.unlink(p)
            removed.append(p)
        except FileNotFoundError:
            pass
        except OSError as e:
            raise OutputError(f"{p}: cannot remove stale temporary file: {e.strerror or e}") from None
    return removed


class OutputSet:
    """Files staged for one atomic-as-possible commit.

    Use as a context manager; :meth:`stage` returns a temporary path in the
    target's directory to write to.  Leaving the block with an exception
    removes every temporary file.  Each staged file is held with a shared
    ``flock`` until it is committed or removed, which marks it as live for
    :func:`stale_temps`.

    With ``root``, every target must lie in ``root`` and its directory is reached
    from ``root`` through real directories only (:func:`open_dir_within`): the
    temporary file is created, written and renamed through that directory's
    descriptor (its ``/proc/self/fd/N`` name), so a directory swapped for a
    symlink at any moment cannot send a write outside ``root``.

    Parameters
    ----------
    root : str or Path, optional
        The directory every output must stay in (a scene build's OUTDIR).
    """

    def __init__(self, root=None) -> None:
        self.root = None if root is None else Path(root)
        self._staged: list[tuple[str, Path, str]] = []   # (temporary path, target, where it is renamed to)
        self._holds: list[int] = []
        self._dirs: dict[Path, int] = {}                  # with root: a target directory -> its descriptor
        self._inputs: dict[str, Path] = {}   # the real path of a file this run reads -> as named
        self._names: set[str] = set()        # the real path each target's name will have

    def read_only(self, *paths) -> None:
        """Mark ``paths``, files this run reads, as never to be written: staging one raises OutputError.

        So an output option naming an input (``--precision-map`` the source, ``shader -o`` the
        manifest) fails before anything is replaced.  An input is known by its real path
        (symlinks followed): the name whose replacement would lose its bytes.

        Parameters
        ----------
        *paths : str or Path
            Input files.

        Returns
        -------
        None
        """
        for p in paths:
            with contextlib.suppress(OSError, ValueError):
                self._inputs.setdefault(os.path.realpath(p), Path(p))

    def check_target(self, target) -> None:
        """Refuse ``target`` now, as :meth:`stage` will, before the work that makes it: OutputError
        when it names one of :meth:`read_only`'s files or an output staged here.  Nothing is
        created or recorded (its directory may not exist yet).

        Parameters
        ----------
        target : str or Path
            The final path.

        Returns
        -------
        None
        """
        target = Path(target)
        self._check_target(target, str(target.parent), record=False)

    def _check_target(self, target: Path, where: str, record: bool = True) -> None:
        """OutputError when ``target`` is already staged here or names one of :meth:`read_only`'s files.

        ``where``: the directory it is created through.  The target's own name is not followed:
        a symlink there is replaced, so it counts as itself.  ``record``: count it as staged.
        """
        real = os.path.join(os.path.realpath(where), target.name)
        if real in self._names:
            raise OutputError(f"{target}: named twice among this run's outputs; each output needs its own name")
        if real in self._inputs:
            named = self._inputs[real]
            what = "is" if str(named) == str(target) else f"is {named},"
            raise OutputError(f"{target}: {what} an input of this run; an input is never overwritten")
        if record:
            self._names.add(real)

    def _directory(self, parent: Path) -> str:
        """The path to create ``parent``'s files through: ``parent``, or with ``root`` its descriptor's name."""
        if self.root is None:
            ensure_dir(parent)
            return str(parent)
        if parent not in self._dirs:
            self._dirs[parent] = _open_output_dir(self.root, parent)
        return fd_name(self._dirs[parent])

    def stage(self, target) -> str:
        """A new temporary file beside ``target``, renamed onto it by :meth:`commit`.

        Parameters
        ----------
        target : str or Path
            The final path (its directory is created).

        Returns
        -------
        str
            The temporary path (``.NAME.XXXX.tmpSUFFIX``), to write to.
        """
        target = Path(target)
        where = self._directory(target.parent)
        self._check_target(target, where)
        with signals_held():  # an interrupt cannot fall between creating the file and recording it
            try:
                fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp" + target.suffix, dir=where)
            except OSError as e:
                raise OutputError(f"{target}: cannot write: {e.strerror or e}") from None
            self._staged.append((tmp, target, os.path.join(where, target.name)))
            self._holds.append(fd)
            fcntl.flock(fd, fcntl.LOCK_SH)
        return tmp

    def name_targets(self, message: str) -> str:
        """``message`` with every temporary path staged here replaced by its target: an error names
        the output, not the file it is staged in.

        Parameters
        ----------
        message : str
            Typically an error's text.

        Returns
        -------
        str
        """
        for tmp, target, _ in self._staged:
            message = message.replace(tmp, str(target))
        return message

    def path_of(self, target) -> Path:
        """Where ``target``'s bytes are now: its staged file, else ``target`` itself.

        Parameters
        ----------
        target : str or Path
            A final path.

        Returns
        -------
        Path
        """
        target = Path(target)
        return next((Path(p) for p, t, _ in self._staged if t == target), target)

    def _release(self) -> None:
        for fd in self._holds + list(self._dirs.values()):
            os.close(fd)
        self._holds.clear()
        self._dirs.clear()

    def write_text(self, target, text: str) -> None:
        """Stage ``text`` (UTF-8) as ``target``; a failed write names ``target`` and the cause.

        Parameters
        ----------
        target : str or Path
            The final path.
        text : str
            Written with LF line ends.

        Returns
        -------
        None
        """
        def write(tmp):
            with open(tmp, "w", encoding="utf-8", newline="\n") as f:
                f.write(text)
        self.write_with(target, write)

    def write_bytes(self, target, data: bytes) -> None:
        """Stage ``data`` as ``target``; a failed write names ``target`` and the cause.

        Parameters
        ----------
        target : str or Path
            The final path.
        data : bytes
            The file's bytes.

        Returns
        -------
        None
        """
        def write(tmp):
            with open(tmp, "wb") as f:
                f.write(data)
        self.write_with(target, write)

    def write_with(self, target, write) -> None:
        """Stage ``target`` and let ``write(temporary path)`` fill it (a writer that takes a file
        name: csv, matplotlib); a failed write names ``target`` and the cause.

        Parameters
        ----------
        target : str or Path
            The final path.
        write : callable(str)
            Writes the file's bytes to the path it is given.

        Returns
        -------
        None
            OutputError on an OSError from ``write``.
        """
        tmp = self.stage(target)
        try:
            write(tmp)
        except OSError as e:
            raise OutputError(f"{target}: cannot write: {e.strerror or e}") from None

    def commit(self) -> None:
        """Rename every staged file into place, in the order staged.

        The interrupt signals are held back during the renames, so an
        interruption cannot leave a mix of old and new outputs; it takes
        effect right after.

        Returns
        -------
        None
            OutputError, with no temporary file left, when a target is something a file may
            not replace (:func:`unreplaceable`: then nothing is renamed) or a rename fails
            (then the targets before it are new, the rest old).
        """
        with signals_held():
            try:
                for _, target, dest in self._staged:  # first, so that a refusal replaces nothing
                    why = unreplaceable(dest)
                    if why:
                        raise OutputError(f"{target}: {why}; not replaced")
                while self._staged:
                    tmp, target, dest = self._staged[0]
                    try:
                        os.chmod(tmp, 0o644)
                        replace_file(tmp, dest)
                    except OSError as e:
                        raise OutputError(f"{target}: cannot write: {e.strerror or e}") from None
                    self._staged.pop(0)
            finally:
                self.abort()  # after a failure: the files not renamed yet (none after success)

    def abort(self) -> None:
        """Remove every staged file (a second interrupt cannot cut this short).

        Returns
        -------
        None
        """
        with signals_held():
            for tmp, _, _ in self._staged:
                try:
                    os.unlink(tmp)
                except FileNotFoundError:
                    pass
            self._staged.clear()
            self._release()

    def __enter__(self) -> "OutputSet":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


class LockBusy(LeanbakeError):
    """The output directory is locked by another leanbake process (``--no-wait``).

    The CLI exits with :attr:`exit_code` 75 (``EX_TEMPFAIL``: try again later).

    Parameters
    ----------
    message : str
        One line for stderr.
    """

    exit_code = 75


#: Walks of :func:`_make_dirs` when parents keep going while it makes them (each walk starts
#: again from what exists); past this many, :func:`ensure_dir` has the last word.
MAKE_DIRS_TRIES = 8


def _make_dirs(path: Path) -> list[Path]:
    """Create ``path`` and its missing parents; returns the ones this call made, deepest first.

    The path is taken as named (a symlink in it is followed: the user chose it).  A
    directory another process makes meanwhile is not counted: only its maker removes it.
    """
    made = []
    try:
        for _ in range(MAKE_DIRS_TRIES):
            missing = []
            p = path
            while not p.exists() and p != p.parent:
                missing.append(p)
                p = p.parent
            try:
                for d in reversed(missing):  # shallowest first
                    try:
                        os.mkdir(d)
                    except FileExistsError:
                        continue
                    if d not in made:  # made again after it went
                        made.insert(0, d)
                break
            except FileNotFoundError:
                continue  # a parent went meanwhile (a failed writer removed what it made): walk again
            except OSError:
                break  # ensure_dir fails the same way, with the one message for it
        ensure_dir(path)
    except BaseException:
        _remove_dirs(made)
        raise
    return made


def _remove_dirs(dirs: list[Path]) -> None:
    """``rmdir`` each of ``dirs`` (deepest first) that is empty; the rest, and errors, are left."""
    for d in dirs:
        with contextlib.suppress(OSError):
            os.rmdir(d)


@contextlib.contextmanager
def output_lock(outdir, *, wait: bool = True, on_wait=None):
    """Hold the exclusive advisory lock of an output directory.

    The lock is ``fcntl.flock`` on ``OUTDIR/.leanbake.lock`` (created when
    missing, never an output, never removed while the directory has other
    files).  It is released when the block ends, or by the kernel when the
    process dies, so a killed build never leaves a directory locked.
    ``OUTDIR`` and its missing parents are created, again after waiting when
    the holder waited for removed them (it failed in directories it made);
    when the block fails and the ones this call made hold nothing but the
    lock file, they are removed again, so a failed run leaves no empty
    output directory behind.

    Parameters
    ----------
    outdir : str or Path
        The output directory.
    wait : bool
        When another process holds the lock: wait for it (True) or raise
        :class:`LockBusy` at once (False).
    on_wait : callable(Path) or None
        Called once, with the lock file's path, before waiting.

    Yields
    ------
    Path
        ``outdir``.
    """
    outdir = Path(outdir)
    lock = outdir / LOCK_NAME
    created: list[Path] = []   # the directories this run made, deepest first
    fd = None
    locked = ok = False
    try:
        told, vanished = False, 0
        while True:
            # Made on every try, not once: the holder we waited for may have failed and
            # removed the directories it made; then they are ours to make (and to remove).
            created = sorted({*created, *_make_dirs(outdir)}, key=lambda p: len(p.parts), reverse=True)
            try:
                fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
            except FileNotFoundError as e:
                if vanished >= MAKE_DIRS_TRIES:
                    raise OutputError(f"{lock}: cannot create the output lock: {e.strerror or e}") from None
                vanished += 1  # a failed holder removed OUTDIR since it was made: make it again
                continue
            except OSError as e:
                raise OutputError(f"{lock}: cannot create the output lock: {e.strerror or e}") from None
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise OutputError(f"{lock}: the output lock is not a regular file")
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                if e.errno not in (errno.EWOULDBLOCK, errno.EACCES):
                    raise OutputError(f"{lock}: cannot lock: {e.strerror or e}") from None
                if not wait:
                    raise LockBusy(f"{outdir}: another leanbake process is writing here "
                                   f"(it holds {lock}); try again later, or drop --no-wait to wait") from None
                if not told and on_wait is not None:
                    on_wait(lock)
                told = True
                fcntl.flock(fd, fcntl.LOCK_EX)
            # The holder before us may have removed the lock file (a failed run
            # in a directory it created): then lock the file that is there now.
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(lock, follow_symlinks=False))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
            fd = None
        locked = True
        yield outdir
        ok = True
    finally:
        if not ok and created:
            # The lock file goes only while we hold it: another holder's must stay. Without
            # it the directories stay too (not empty), for that holder.
            _remove_if_only_lock(created, lock if locked else None)
        if fd is not None:
            os.close(fd)


class NewDirectories:
    """The directories below ``root`` a run is about to make, removed again when the run fails
    and leaves them empty (the output lock does the same for ``root`` itself).

    The run's writers make them, possibly in other processes (a build's workers), so they are
    not known by who made them: :meth:`note` records those of a run's directories that are
    missing before it writes.  The run must hold ``root``'s lock (:func:`output_lock`), so no
    other leanbake writer makes them meanwhile.  Use as a context manager: leaving the block
    with an exception removes each noted directory that is then empty, deepest first, reached
    from ``root`` through real directories (:func:`open_dir_within`) and removed with
    ``rmdir``, which never follows a symlink, so nothing outside ``root`` is touched.

    Parameters
    ----------
    root : str or Path
        The output directory.
    """

    def __init__(self, root) -> None:
        self.root = Path(root)
        self._missing: set[tuple[str, ...]] = set()   # components below root

    def note(self, dirs) -> None:
        """Record which of ``dirs``, and of their parents below ``root``, do not exist now.

        Parameters
        ----------
        dirs : iterable of str or Path
            Directories relative to ``root`` (``.``: ``root`` itself, never noted).

        Returns
        -------
        None
            OutputError for a directory not below ``root``.
        """
        for d in dirs:
            parts = _parts_below(self.root, self.root / d)
            for n in range(1, len(parts) + 1):
                if not os.path.lexists(self.root.joinpath(*parts[:n])):  # nor anything below it
                    self._missing.update(parts[:k] for k in range(n, len(parts) + 1))
                    break

    def remove_empty(self) -> None:
        """Remove every noted directory that is empty now, deepest first; others, and errors, are left.

        Returns
        -------
        None
        """
        for parts in sorted(self._missing, key=len, reverse=True):
            try:
                fd = open_dir_within(self.root, parts[:-1])
            except (NotRealDirectory, OSError):
                continue
            if fd is None:
                continue
            try:
                os.rmdir(parts[-1], dir_fd=fd)  # not a symlink's target: rmdir fails on a symlink
            except OSError:
                pass
            finally:
                os.close(fd)

    def __enter__(self) -> "NewDirectories":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.remove_empty()


def _remove_if_only_lock(created: list[Path], lock: Path | None) -> None:
    """Remove the directories a failed run created (deepest first) when they hold nothing but
    the lock file ``lock`` (None: not this run's to remove, so they must be empty)."""
    with contextlib.suppress(OSError):
        if lock is not None and [p.name for p in created[0].iterdir()] == [LOCK_NAME]:
            os.unlink(lock)
    _remove_dirs(created)
