"""The private folder the compiled training step caches in, checked so nothing foreign is loaded from it.

numba's cache (``numba/``, see :mod:`pourfeel.estimators.jit`) lives under one cache root and is
opened by :func:`open_private_dir`:

* every folder on the way to the cache root must be writable by nobody but its owner, and owned
  by this user or root (a sticky folder such as /tmp is fine);
* pourfeel's own folders (the cache root and the kernel's subfolder) must be owned by this user,
  are tightened to 0700, and may not be symbolic links;
* the walk opens each folder relative to the one above (``O_NOFOLLOW``), so what is checked is
  what is used: the caller gets an open descriptor of the checked folder.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

O_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
O_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
DIR_FLAGS = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | O_NOFOLLOW | O_CLOEXEC
"""Flags that open a folder without following a symbolic link."""


class UnsafeCache(Exception):
    """A folder or file of the kernel cache could have been written by someone else."""


def cache_root() -> Path:
    """The cache root: ``POURFEEL_CACHE_DIR``, else ``$XDG_CACHE_HOME/pourfeel``, else ``~/.cache/pourfeel``."""
    root = os.environ.get("POURFEEL_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "pourfeel")
    return Path(os.path.abspath(root))


def _uid() -> int:
    return os.geteuid()


def uid() -> int:
    """This process's effective user id (one place, so tests can pretend to be someone else)."""
    return _uid()


def _open_dir(name: str, parent_fd: int, where: str) -> int:
    """An fd of folder ``name`` in ``parent_fd`` (created 0700 if missing); symlinks refused."""
    for attempt in (0, 1):
        try:
            return os.open(name, DIR_FLAGS, dir_fd=parent_fd)
        except FileNotFoundError:
            if attempt:
                raise
            try:
                os.mkdir(name, 0o700, dir_fd=parent_fd)
            except FileExistsError:
                pass
        except OSError as exc:
            if exc.errno in (errno.ELOOP, errno.ENOTDIR):
                raise UnsafeCache(f"{where} is a symbolic link or not a folder") from None
            raise
    raise AssertionError("unreachable")


def _check_ancestor(fd: int, where: str) -> None:
    st = os.fstat(fd)
    if st.st_uid not in (uid(), 0):
        raise UnsafeCache(f"folder {where} is owned by uid {st.st_uid}, neither this user ({uid()}) nor root")
    if st.st_mode & 0o022 and not st.st_mode & stat.S_ISVTX:
        raise UnsafeCache(f"folder {where} is writable by group or others (mode {stat.S_IMODE(st.st_mode):o})")


def check_own_dir(fd: int, where: str) -> None:
    """Refuse a folder not owned by this user; tighten ours to 0700."""
    st = os.fstat(fd)
    if st.st_uid != uid():
        raise UnsafeCache(f"folder {where} is owned by uid {st.st_uid}, not by this user ({uid()})")
    if stat.S_IMODE(st.st_mode) & 0o077:
        os.fchmod(fd, 0o700)  # our own folder: only we may write (or list) it
        if stat.S_IMODE(os.fstat(fd).st_mode) & 0o077:
            raise UnsafeCache(f"folder {where} could not be made private (mode 700)")


def open_private_dir(sub: str) -> tuple[int, Path]:
    """An open descriptor of the checked ``<cache root>/<sub>`` folder, and its path (see above).

    The caller closes the descriptor.

    Raises:
        UnsafeCache: a folder on the way could have been written by someone else.
    """
    root = cache_root()
    if not root.name:
        raise UnsafeCache(f"the cache root {root} cannot be a filesystem root")
    # folders above pourfeel's own: symlinks there (a linked home) are resolved, then every real
    # folder from / down is checked
    parent = Path(os.path.realpath(root.parent))
    fd = os.open("/", DIR_FLAGS)
    try:
        _check_ancestor(fd, "/")
        here = Path("/")
        for part in parent.parts[1:]:
            here = here / part
            nfd = _open_dir(part, fd, str(here))
            os.close(fd)
            fd = nfd
            _check_ancestor(fd, str(here))
        for where, name in ((parent / root.name, root.name), (parent / root.name / sub, sub)):
            nfd = _open_dir(name, fd, str(where))
            os.close(fd)
            fd = nfd
            check_own_dir(fd, str(where))
    except BaseException:
        os.close(fd)
        raise
    return fd, parent / root.name / sub
