"""Outputs are whole or absent, never replace an input, and get the usual permissions.

- :func:`atomic_write`: one file, written to a temporary sibling and renamed over the target.
- :func:`atomic_folder`: a folder of files (the simulate report), built as a temporary
  sibling and renamed into place; an older report there is replaced as a whole, never mixed.
- :func:`check_output`: the checks a command runs on ``--out`` *before* its work (folder
  exists and is writable, not a folder where a file is wanted, not one of the inputs).

Permissions: a new file gets ``0666 & ~umask`` (a new folder ``0777 & ~umask``) as if made
by ``open``/``mkdir``; a file written over an existing one keeps that file's mode, and a
symbolic link is followed (the file it names is replaced, the link stays).

Failures while writing (no permission, read-only or full disk) raise
:class:`sewtwin.errors.OutputError` naming the file; nothing is left behind.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import shutil
import stat
import tempfile
from pathlib import Path

from sewtwin.errors import OutputError

__all__ = ["atomic_write", "atomic_folder", "check_output", "current_umask"]

# errors of the write itself (the body of atomic_write may also raise unrelated OSErrors)
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EIO,
                 errno.EACCES, errno.EPERM}
_TMP_TAG = ".sewtwin-tmp-"


def current_umask() -> int:
    """The process's umask (read without changing it where the OS allows)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore (not thread-safe, but brief)
    os.umask(mask)
    return mask


def _why(e: OSError) -> str:
    return e.strerror or str(e)


def _target(path: Path) -> Path:
    """The file a write to ``path`` replaces: the end of a symlink chain."""
    if path.is_symlink():
        return Path(os.path.realpath(path))
    return path


@contextlib.contextmanager
def atomic_write(path, mode: str = "w", **open_kwargs):
    """Open a temporary file beside ``path``; on success rename it over ``path``.

    If the body raises, the temporary file is removed and ``path`` is left as it was.

    Parameters
    ----------
    path : str or path-like
        Final file name. Its folder must exist. A symlink is followed.
    mode : {"w", "wb"}
        Text or binary.
    **open_kwargs
        Passed to :func:`open` (``newline``, ``encoding``).

    Yields
    ------
    file object open for writing.

    Raises
    ------
    sewtwin.errors.OutputError
        ``path`` is a folder, or the file cannot be created or written (permission,
        read-only or full disk); nothing is left behind.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"Expected mode 'w' or 'wb', got {mode!r}")
    path = _target(Path(path))
    if path.is_dir():
        raise OutputError("is a folder; expected a file name", file=path)
    try:
        perms = stat.S_IMODE(path.stat().st_mode)
    except OSError:
        perms = 0o666 & ~current_umask()
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}{_TMP_TAG}{os.getpid()}-",
                                   suffix=".tmp", dir=path.parent or ".")
    except OSError as e:
        raise OutputError(f"cannot write: {_why(e)}", file=path) from None
    done = False
    try:
        try:
            os.fchmod(fd, perms)
            f = os.fdopen(fd, mode, **open_kwargs)
        except BaseException:
            os.close(fd)
            raise
        with f:
            with _write_errors(path):
                yield f
            with _write_errors(path, every=True):
                f.flush()
                os.fsync(f.fileno())
        with _write_errors(path, every=True):
            os.replace(tmp, path)
        done = True
    finally:
        if not done:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


@contextlib.contextmanager
def _write_errors(path: Path, every: bool = False):
    """OSError of a write -> OutputError naming ``path`` (``every``: whatever the errno)."""
    try:
        yield
    except OSError as e:
        if every or e.errno in _WRITE_ERRNOS:
            raise OutputError(f"cannot write: {_why(e)}", file=path) from None
        raise


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale(parent: Path, name: str) -> None:
    """Remove temporary siblings of ``name`` left by a sewtwin process that was killed."""
    pat = re.compile(re.escape(f".{name}{_TMP_TAG}") + r"(\d+)-")
    with contextlib.suppress(OSError):
        for p in parent.iterdir():
            m = pat.match(p.name)
            if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    with contextlib.suppress(OSError):
                        p.unlink()


@contextlib.contextmanager
def atomic_folder(path, *, replaceable=None):
    """Build a folder as a temporary sibling of ``path``; on success move it to ``path``.

    The body writes its files into the yielded folder. If it raises (or the process is
    killed), ``path`` is left as it was (a killed run's temporary sibling is removed by the
    next run). An existing ``path`` is replaced as a whole, never merged: the old folder is
    moved aside, the new one renamed in, the old one removed.

    Parameters
    ----------
    path : str or path-like
        The folder to create or replace.
    replaceable : callable, optional
        ``replaceable(existing_path) -> bool``: whether an existing folder may be replaced
        (e.g. it holds an older report). Default: only an empty folder.

    Yields
    ------
    Path
        The temporary folder to fill.

    Raises
    ------
    sewtwin.errors.OutputError
        ``path`` is a file, or an existing folder that may not be replaced, or the folder
        cannot be written.
    """
    path = Path(path)
    replaceable = replaceable or (lambda p: not any(p.iterdir()))
    _check_folder_target(path, replaceable)
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        _remove_stale(parent, path.name)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}{_TMP_TAG}{os.getpid()}-",
                                    dir=parent))
        os.chmod(tmp, 0o777 & ~current_umask())
    except OSError as e:
        raise OutputError(f"cannot create the folder: {_why(e)}", file=path) from None
    old = None
    done = False
    try:
        with _write_errors(path):
            yield tmp
        with _write_errors(path, every=True):
            if path.is_dir():
                old = Path(tempfile.mkdtemp(
                    prefix=f".{path.name}{_TMP_TAG}{os.getpid()}-old-", dir=parent))
                os.replace(path, old / path.name)  # aside, in one rename
            os.replace(tmp, path)
        done = True
    finally:
        if not done:
            shutil.rmtree(tmp, ignore_errors=True)
            if old is not None and not path.exists() and (old / path.name).exists():
                with contextlib.suppress(OSError):
                    os.replace(old / path.name, path)  # put the older folder back
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def _check_folder_target(path: Path, replaceable, field: str = "--out") -> None:
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        raise OutputError("exists and is not a folder; expected a new folder name or an "
                          "older report folder", file=path, field=field)
    if path.is_dir():
        try:
            ok = replaceable(path)
        except OSError as e:
            raise OutputError(f"cannot read the folder: {_why(e)}", file=path, field=field) from None
        if not ok:
            raise OutputError("is a folder that holds other files (not an older report); "
                              "expected a new folder name, an empty folder or an older "
                              "report folder", file=path, field=field)


def _same(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _inside(inner: Path, outer: Path) -> bool:
    try:
        inner, outer = inner.resolve(), outer.resolve()
    except OSError:
        return False
    return inner == outer or outer in inner.parents


def check_output(path, *, inputs=(), folder: bool = False, replaceable=None,
                 field: str = "--out") -> Path:
    """Check an output path before the work that produces it.

    Parameters
    ----------
    path : str or path-like
        The ``--out`` of a command.
    inputs : iterable of path-like
        The command's input files; the output must not replace (or, for a folder, contain)
        any of them.
    folder : bool
        The output is a folder (the simulate report) rather than a file.
    replaceable : callable, optional
        For a folder: ``replaceable(existing) -> bool`` (see :func:`atomic_folder`).
    field : str
        The option the errors name (``--out``, ``--plot``).

    Returns
    -------
    Path

    Raises
    ------
    sewtwin.errors.OutputError
        Naming ``field``: the folder to write into does not exist or is not writable,
        a folder is in the way of a file (or a file of a folder), or an input would be
        replaced.
    """
    path = Path(path)
    inputs = [Path(p) for p in inputs if p is not None]
    target = _target(path)
    for src in inputs:
        if (folder and _inside(src, path)) or (not folder and (_same(target, src)
                                                              or _inside(target, src))):
            raise OutputError(f"would replace the input {src}; choose another output",
                              file=path, field=field)
    if folder:
        _check_folder_target(path, replaceable or (lambda p: not any(p.iterdir())), field)
        parent = path.parent
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent  # atomic_folder creates the missing folders
        if not parent.is_dir():
            raise OutputError(f"cannot make a folder under {parent}: it is a file", file=path,
                              field=field)
    else:
        if target.is_dir():
            raise OutputError("is a folder; expected a file name", file=path, field=field)
        parent = target.parent
        if not parent.is_dir():
            raise OutputError("the folder to write into does not exist", file=path,
                              field=field)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write into {parent}: permission denied", file=path,
                          field=field)
    return path
