"""Writing a file so that an interruption leaves nothing behind: neither a half-written file under the final
name nor a stray temporary file."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """A fresh temporary file next to `path`, for the block to write; renamed to `path` when the block ends
    normally, removed when it raises anything (KeyboardInterrupt included; the `qsrk` CLI turns SIGTERM and
    SIGHUP into KeyboardInterrupt too).

    The temporary keeps `path`'s extension (writers such as OpenCV pick the format from it), has a unique name
    (two writers of the same output do not clash) and gets the permissions a new file would get.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it 0600, private
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
