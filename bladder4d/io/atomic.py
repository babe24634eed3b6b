"""Safe outputs: never one of the inputs, only regular files, written whole or not at all.

Every output is written to a temporary file beside its target and renamed over it only when
complete, so a reader sees the previous file or the new one, never half of one. A symlinked
output is written through to the file it points to (the link stays a link).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import stat
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from bladder4d.errors import BadInput


def writable_target(target: str | Path, kind: str = "file") -> Path:
    """The path an output ``target`` is really written to: a symlink's final target.

    Refuses an existing target that is not a regular file (``kind="file"``) or a folder
    (``kind="folder"``): a character device such as ``/dev/null``, a FIFO or a socket would be
    replaced by a regular file by the rename, for every user of the machine.
    """
    path = Path(target)
    real = Path(os.path.realpath(path)) if path.is_symlink() else path
    if os.path.lexists(real):
        mode = os.stat(real).st_mode if real.exists() else 0
        wanted = stat.S_ISDIR(mode) if kind == "folder" else stat.S_ISREG(mode)
        if not wanted:
            what = ("a folder" if stat.S_ISDIR(mode) else "a file" if stat.S_ISREG(mode)
                    else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
                    else "a broken link" if not mode else "a FIFO or socket")
            raise BadInput(f"{target}: the output is {what}; give a {kind} path")
    return real


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def refuse_input_as_output(outputs: Iterable[str | Path | None],
                           inputs: Iterable[str | Path | None]) -> None:
    """Raise BadInput when an output is one of the inputs (same path, link or inode), or lies
    inside an input folder of frames (it would change the input's content hash)."""
    sources = [Path(p) for p in inputs if p is not None]
    for out in (Path(p) for p in outputs if p is not None):
        for source in sources:
            if not os.path.lexists(source):
                continue
            inside = source.is_dir() and os.path.realpath(out).startswith(
                os.path.realpath(source) + os.sep)
            if _same_file(out, source) or inside:
                raise BadInput(f"{out}: the output would overwrite the input {source}; "
                               "choose another output path with -o")


def _cannot_write(target: Path, exc: OSError) -> BadInput:
    reason = exc.strerror or type(exc).__name__
    return BadInput(f"{target}: cannot write the output ({reason}); any earlier file there "
                    "is left intact")


@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success rename it onto ``target``.

    On any exception (including KeyboardInterrupt) the temporary file is removed and an
    earlier ``target`` is left untouched. A failing write (full disk, no permission, file
    size limit) becomes one BadInput line naming ``target``, not the temporary file.
    """
    target = Path(target)
    real = writable_target(target)
    try:
        real.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{real.name}.", suffix=".tmp", dir=real.parent)
    except OSError as exc:
        raise _cannot_write(target, exc) from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp_path, real)
    except OSError as exc:
        tmp_path.unlink(missing_ok=True)
        if exc.errno is None:  # not a system write error (h5py wraps some of its own)
            raise
        raise _cannot_write(target, exc) from None
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_folder(target: str | Path) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``target``; on success it replaces ``target``
    as a whole (an earlier folder there is removed only after the new one is complete)."""
    target = Path(target)
    real = writable_target(target, kind="folder")
    try:
        real.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{real.name}.", suffix=".tmp", dir=real.parent))
    except OSError as exc:
        raise _cannot_write(target, exc) from None
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        if real.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{real.name}.", suffix=".old",
                                        dir=real.parent))
            os.replace(real, old / real.name)
            os.replace(tmp, real)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, real)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError) and exc.errno is not None:
            raise _cannot_write(target, exc) from None
        raise


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask
