"""Atomic file output: a new file gets the target's name only once it is complete.

On Linux the bytes go to an anonymous file (``O_TMPFILE``) in the target's folder, which the
kernel deletes if the process dies, even by SIGKILL; once complete and fsynced it is linked to
a hidden name beside the target and renamed over it. Where ``O_TMPFILE`` is unsupported (other
systems, some file systems) a hidden ``.NAME.*.tmp`` beside the target is used instead and
removed on any exception (a SIGKILL can leave that one). Readers see the old file or the
complete new one. A replaced file keeps its permission bits; a new one gets the usual
``0o666 & ~umask``. A read-only target (or folder) is refused before anything is written.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
import shutil
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from rfmpose.errors import UserError

_PROC_FD = "/proc/self/fd"
# O_BINARY: no newline translation on Windows (text or binary is decided by os.fdopen).
_NAMED_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)


def _writable(path: str) -> bool:
    """Writable by this process and not marked read-only (root ignores the mode bits)."""
    return os.access(path, os.W_OK) and bool(os.stat(path).st_mode & 0o222)


def check_writable(path: str | os.PathLike) -> None:
    """Refuse ``path`` if it exists read-only, is not a regular file (a symlink, a device such as
    ``/dev/null``, a pipe, a folder: rfmpose replaces regular files only and never writes through
    a link), or lies in a read-only folder.

    Raises:
        UserError: Naming the file or folder and what it is.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    if os.path.islink(path):
        raise UserError(f"{path} is a symbolic link; rfmpose does not replace links or write through them "
                        "(give the path of a regular file)")
    if os.path.exists(path) and not os.path.isfile(path):
        what = "a folder" if os.path.isdir(path) else "not a regular file (a device, a pipe or a socket)"
        raise UserError(f"{path} is {what}; rfmpose writes regular files only and leaves it as it is")
    if os.path.exists(path) and not _writable(path):
        raise UserError(f"{path} is read-only; not replacing it (make it writable or write elsewhere)")
    if os.path.isdir(directory) and not _writable(directory):
        raise UserError(f"{path}: its folder {directory} is read-only; cannot write there")


def _hidden_name(directory: str, base: str) -> str:
    return os.path.join(directory, f".{base}.{secrets.token_hex(4)}.tmp")


def _open_anonymous(directory: str) -> int | None:
    """An unnamed file in ``directory`` (``O_TMPFILE``), or None where that is unsupported."""
    flag = getattr(os, "O_TMPFILE", None)
    if flag is None or not os.path.isdir(_PROC_FD):
        return None
    try:  # mode 0o666: the kernel applies the umask (and a default ACL) as for any new file
        return os.open(directory, flag | os.O_WRONLY, 0o666)
    except OSError:  # EOPNOTSUPP, EISDIR (kernels without O_TMPFILE), ...
        return None


def _open_named(directory: str, base: str) -> tuple[int, str]:
    """A new hidden file beside the target, and its name."""
    while True:
        name = _hidden_name(directory, base)
        with contextlib.suppress(FileExistsError):
            return os.open(name, _NAMED_FLAGS, 0o666), name


def _link_anonymous(fd: int, directory: str, base: str) -> str:
    """Give the anonymous file ``fd`` a hidden name beside the target; that name."""
    proc = os.open(_PROC_FD, os.O_RDONLY | os.O_DIRECTORY)
    try:
        while True:
            name = _hidden_name(directory, base)
            with contextlib.suppress(FileExistsError):
                # A dir fd makes os.link use linkat(AT_SYMLINK_FOLLOW): plain link() would link
                # /proc's symlink itself (EXDEV) instead of the file it points to.
                os.link(str(fd), name, src_dir_fd=proc, follow_symlinks=True)
                return name
    finally:
        os.close(proc)


def _keep_mode(fd: int, name: str | None, path: str) -> None:
    """Give the new file the permission bits of an existing ``path``."""
    try:
        bits = os.stat(path).st_mode & 0o777
    except FileNotFoundError:
        return
    if name is None:
        os.fchmod(fd, bits)
    else:
        os.chmod(name, bits)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", **kwargs: Any) -> Iterator[IO]:
    """Open a new file for writing; on success it replaces ``path`` atomically.

    Args:
        path: The final file.
        mode: ``"w"`` (text) or ``"wb"`` (binary).
        **kwargs: Passed to ``open`` (e.g. ``encoding``).

    On an exception (or a kill, on Linux) nothing is left behind and ``path`` is untouched.

    Raises:
        UserError: ``path`` or its folder is read-only (nothing is written).
    """
    path = os.fspath(path)
    directory, base = os.path.split(os.path.abspath(path))
    check_writable(path)
    os.makedirs(directory, exist_ok=True)
    fd = _open_anonymous(directory)
    name = None
    if fd is None:
        fd, name = _open_named(directory, base)
    try:
        try:
            _keep_mode(fd, name, path)
            fh = os.fdopen(fd, mode, **kwargs)
        except BaseException:
            os.close(fd)
            raise
        with fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
            if name is None:
                name = _link_anonymous(fh.fileno(), directory, base)
        os.replace(name, path)
    except BaseException:
        if name is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(name)
        raise


def json_safe(obj: Any) -> Any:
    """``obj`` as strict-JSON data: NaN and infinities become None; tensors, arrays and numpy
    scalars become (lists of) Python numbers; tuples become lists."""
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):  # torch / numpy
        return json_safe(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    """Write ``obj`` as strict JSON (see :func:`json_safe`), atomically."""
    with atomic_write(path, "w", encoding="utf-8") as fh:
        json.dump(json_safe(obj), fh, indent=indent, allow_nan=False)
        fh.write("\n")


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text``, atomically."""
    with atomic_write(path, "w", encoding="utf-8") as fh:
        fh.write(text)


def torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` to ``path``, atomically."""
    import torch

    with atomic_write(path, "wb") as fh:
        torch.save(obj, fh)


@contextlib.contextmanager
def _naming(path: str) -> Iterator[None]:
    """Re-raise an ``OSError`` as one whose ``filename`` is the target ``path`` (not its staging
    file; ENOSPC names none), of the same type."""
    try:
        yield
    except OSError as exc:
        if exc.errno is None:
            raise
        raise OSError(exc.errno, exc.strerror, path) from exc


class StreamedFile:
    """A text file written as it goes into a hidden staging file beside ``path`` (the names of
    :func:`write_files`), flushed per :meth:`write`; it gets ``path``'s name only when
    :func:`write_files` commits it with the other files of its transaction, and
    :meth:`discard` removes it (a SIGKILL can leave the hidden file).

    Raises:
        UserError: ``path`` is refused by :func:`check_writable` (nothing is written).
    """

    def __init__(self, path: str | os.PathLike, encoding: str = "utf-8") -> None:
        self.path = os.fspath(path)
        check_writable(self.path)
        directory, base = os.path.split(os.path.abspath(self.path))
        os.makedirs(directory, exist_ok=True)
        fd, self.staging = _open_named(directory, base)
        try:
            _keep_mode(fd, self.staging, self.path)
            self._fh: IO | None = os.fdopen(fd, "w", encoding=encoding)
        except BaseException:
            os.close(fd)
            os.unlink(self.staging)
            raise

    def write(self, text: str) -> None:
        """Append ``text`` (one write, then a flush: a reader never sees half of it)."""
        self._fh.write(text)
        self._fh.flush()

    def close(self) -> None:
        """Sync and close the staging file (it keeps its hidden name)."""
        if self._fh is not None:
            fh, self._fh = self._fh, None
            with fh:
                fh.flush()
                os.fsync(fh.fileno())

    def discard(self) -> None:
        """Close and remove the staging file (nothing if it was committed)."""
        if self._fh is not None:
            fh, self._fh = self._fh, None
            fh.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.staging)


def write_files(files: Mapping[str | os.PathLike, str | bytes], streamed: Sequence[StreamedFile] = ()) -> None:
    """Write several files as one transaction: each is staged beside its target (a hidden file,
    synced), and only when all are staged are they renamed into place, so a failure (a full
    disk, a read-only target) leaves every previous file as it was.

    Args:
        files: Target path -> content.
        streamed: :class:`StreamedFile` s already written, renamed into place with the others
            (on a failure they stay staged: their owner discards them).

    Raises:
        UserError: A target that :func:`check_writable` refuses (nothing is written).
        OSError: A write that failed (nothing is replaced); its ``filename`` is the target.
    """
    targets = [(os.fspath(path), data) for path, data in files.items()]
    for path in [p for p, _ in targets] + [s.path for s in streamed]:
        check_writable(path)
    staged: list[tuple[str, str]] = []
    try:
        for stream in streamed:
            with _naming(stream.path):
                stream.close()
        for path, data in targets:
            with _naming(path):
                directory, base = os.path.split(os.path.abspath(path))
                os.makedirs(directory, exist_ok=True)
                fd, name = _open_named(directory, base)
                staged.append((name, path))
                _keep_mode(fd, name, path)
                with os.fdopen(fd, "wb") as fh:
                    fh.write(data.encode("utf-8") if isinstance(data, str) else data)
                    fh.flush()
                    os.fsync(fh.fileno())
    except BaseException:
        for name, _ in staged:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(name)
        raise
    for name, path in [(s.staging, s.path) for s in streamed] + staged:
        os.replace(name, path)


# -- staging folders: a folder output is made beside its target, then renamed into place --------
def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def staging_folder(target: str | os.PathLike, kind: str = "partial") -> Path:
    """``.NAME.KIND-PID`` beside ``target``: where this process builds (``partial``) or parks
    (``old``) a folder output before the renames that put it in place."""
    target = Path(target)
    return target.parent / f".{target.name}.{kind}-{os.getpid()}"


def remove_stale_staging(target: str | os.PathLike) -> None:
    """Remove the staging folders of ``target`` (:func:`staging_folder`) that killed processes
    left behind; those of a live process are its own."""
    target = Path(target)
    for folder in target.parent.glob(f".{target.name}.*-*"):
        kind, _, pid = folder.name[len(target.name) + 2:].rpartition("-")
        if kind in ("partial", "old") and pid.isdigit() and not _process_alive(int(pid)):
            shutil.rmtree(folder, ignore_errors=True)

