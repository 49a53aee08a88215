"""Output files: the checks every command runs before any work, and the one atomic writer of every file.

`check_outputs` refuses, before a command reads or computes anything, an output that
  - has a suffix other than what the command writes (a model under a .csv name, a table under .npz, ...),
  - names a folder, or a file in a folder that does not exist,
  - is one of the command's input files (the same file: symbolic and hard links included),
  - is another output of the same command,
  - lies inside an input video folder as one of its files or its ground truth (tracks.parquet, labels*), or
    is the ground truth of the data set the video folder belongs to (<dataset>/tracks.parquet next to
    dataset.json; experiments/simkitchen/dataset.py).
`atomic_output` writes under a temporary name next to the final one and renames it into place, so an
interruption leaves no half-written file; the file gets the permissions a plain open() gives a new file
(0666 & ~umask), or keeps those of the file it replaces.
"""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

from .errors import QSRKError

MODEL_SUFFIXES = (".npz",)
TABLE_SUFFIXES = (".csv", ".parquet", ".pq")
ANIMATION_SUFFIXES = (".gif", ".mp4", ".avi")
SUFFIXES = {"model": MODEL_SUFFIXES, "table": TABLE_SUFFIXES, "animation": ANIMATION_SUFFIXES}
WHAT = {"model": "a model file", "table": "a track table", "animation": "an animation"}

# Names in a video folder that hold its ground truth or its recording (perception/video.py); protected even
# when absent, because perceive and overlay read them as the folder's truth once they exist.
VIDEO_TRUTH_NAMES = ("tracks.parquet", "poses.parquet", "camera.json", "objects.json", "activities.json")


class Output(NamedTuple):
    """One file a command will write: the flag that names it, its path and its kind (a key of SUFFIXES)."""

    flag: str
    path: str | os.PathLike
    kind: str


def check_outputs(outputs: Iterable[Output], inputs: Mapping[str, str | os.PathLike | None] | None = None,
                  videos: Iterable[str | os.PathLike] = ()) -> None:
    """Raise QSRKError naming the flag, the expected and the actual value when an output may not be written.

    inputs: flag -> input path (None or a path that does not exist: skipped; the command reports those);
    videos: the input video folders. See the module docstring for the rules.
    """
    outputs = [o for o in outputs if o.path is not None]
    inputs = {flag: Path(p) for flag, p in (inputs or {}).items() if p is not None and Path(p).is_file()}
    folders = [Path(v) for v in videos if Path(v).is_dir()]
    seen: dict[str, str] = {}
    for out in outputs:
        path = Path(out.path)
        _check_name(out.flag, path, out.kind)
        real = os.path.realpath(path)
        if real in seen:
            raise QSRKError(f"{out.flag}: expected a file other than {seen[real]}'s, got the same {str(path)!r}")
        seen[real] = out.flag
        for flag, source in inputs.items():
            if _same_file(path, source):
                raise QSRKError(f"{out.flag}: expected a new file, got {str(path)!r}, which is the input {flag} "
                                f"{str(source)!r}; writing it would destroy the input")
        for folder in folders:
            reason = _video_truth(path, folder)
            if reason:
                raise QSRKError(f"{out.flag}: expected a new file, got {str(path)!r}, which is {reason}; writing it "
                                "would destroy the input")


def _check_name(flag: str, path: Path, kind: str) -> None:
    suffixes = SUFFIXES[kind]
    if path.suffix.lower() not in suffixes:
        names = suffixes[0] if len(suffixes) == 1 else f"{', '.join(suffixes[:-1])} or {suffixes[-1]}"
        raise QSRKError(f"{flag}: expected a {names} file ({WHAT[kind]}), got {str(path)!r} "
                        f"(suffix {path.suffix or 'none'!r})")
    if path.is_dir():
        raise QSRKError(f"{flag}: expected a file name, got the folder {str(path)!r}")
    parent = path.parent
    if not parent.is_dir():
        raise QSRKError(f"{flag}: expected a file in an existing folder, got {str(path)!r} (folder "
                        f"{str(parent)!r} does not exist; create it first)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise QSRKError(f"{flag}: expected a file in a writable folder, got {str(path)!r} (folder {str(parent)!r} "
                        "is not writable)")


def _same_file(a: Path, b: Path) -> bool:
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return a.exists() and os.path.samefile(a, b)  # hard links
    except OSError:
        return False


def _video_truth(path: Path, folder: Path) -> str | None:
    """Why writing `path` would overwrite data of the video folder `folder`, or None."""
    real, root = Path(os.path.realpath(path)), Path(os.path.realpath(folder))
    dataset = root.parent
    if (dataset / "dataset.json").is_file() and real == dataset / "tracks.parquet":
        return f"the ground truth of the data set {str(dataset)!r} of the input video folder {str(folder)!r}"
    if not real.is_relative_to(root):
        return None
    if real.name in VIDEO_TRUTH_NAMES or real.name.lower().startswith("labels"):
        return f"the ground truth or recording of the input video folder {str(folder)!r}"
    if real.exists():
        return f"a file of the input video folder {str(folder)!r}"
    return None


def current_umask() -> int:
    """The process umask, read without changing it where the system allows (os.umask sets it, racing threads)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """A fresh temporary file next to `path` for the block to write; renamed to `path` when the block ends
    normally, removed when it raises anything (KeyboardInterrupt included; `qsrk` turns SIGTERM and SIGHUP
    into KeyboardInterrupt too), so an interruption leaves neither a half-written output nor a stray file.

    The temporary name is unique (two writers of one output do not clash) and ends in path's suffix, for
    writers that choose the format by it (np.savez, Pillow, OpenCV). The result gets the permissions a plain
    open() would give: 0666 & ~umask for a new file, the replaced file's mode otherwise (mkstemp's are 0600).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = stat.S_IMODE(path.stat().st_mode) if path.is_file() else 0o666 & ~current_umask()
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=f".partial{path.suffix}")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise

@contextmanager
def atomic_folder(path: str | os.PathLike) -> Iterator[Path]:
    """A fresh temporary folder next to `path` for the block to fill; when the block ends normally it replaces
    `path` (an older folder there is removed first) by one rename, so readers find the old folder, nothing, or
    the whole new one, never a half-written one; removed when the block raises anything (as atomic_output)."""
    import shutil

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".partial"))
    try:
        yield tmp
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
