"""The perception cache: one `perceive_video` pass per video and perception source, kept on disk.

Every estimator of the experiments reads one of two perceptions of a video (or its exact metrics):
  "segmenter"   the shipped ONNX segmenter (`perception.load_default()`);
  "true-masks"  the rendered instance masks (masks/), which separates segmentation error from depth error;
  "segmenter-carry"  the segmenter with occlusion carry-forward (perception.occlusion, the default CarryOptions:
                a vanished object's last cloud carried while nothing that moves touches it; issue #11);
  "segmenter-carry-both"  the same carried both ways (CarryOptions(backward=True), offline: an object's next
                seen cloud is carried back too, e.g. an item inside the closed refrigerator from the first frame);
  "segmenter-carry-attached"  carried both ways, and the hand carried with the human's centre while hidden
                (CarryOptions(backward=True, attached=(("hand", "human"),))).
One pass with a `perception.objects.ObjectRecorder` yields both the metric table (m1..m5, what the DBNs read)
and the per-object boxes, rectangles and points (what the box and mesh baselines read), so the three tables
share one perception of each video. Layout:

  <cache_dir>/<source key>/<set folder>/<video name>/
      metrics.parquet   the perceive_video table (exact labels, since_seen_* columns included)
      objects.parquet   ObjectRecorder.table()
      points.npz        ObjectRecorder.points() flat: points [N, 3] float32, frame [K], object [K], start [K + 1]
                        (the points of entry k are points[start[k]:start[k + 1]])
      meta.json         source, model, samples and the fingerprint of the video folder it was made from

The source key is "true-masks", or "segmenter-<first 10 hex digits of the model file's SHA-256>" (with "-carry-"
and 8 hex digits of the carry options' hash for the carrying sources) so that another model or other carry
options get another cache; the set folder is the video folder's parent's name (experiments.videos names it by
every rendering parameter), so one video rendered at two rates, noise levels or camera counts has two caches. A cache folder is written under a temporary name and renamed into place when complete:
an interrupted run leaves no half cache. A cache whose fingerprint (a hash of the video's camera.json
files, objects.json and tracks.parquet) no longer matches its video folder is made again.
"""

from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from qsr_kinematics.errors import QSRKError

SOURCES = ("segmenter", "true-masks", "segmenter-carry", "segmenter-carry-both", "segmenter-carry-attached")
CACHE_FILES = ("metrics.parquet", "objects.parquet", "points.npz", "meta.json")
FINGERPRINT_FILES = ("objects.json", "tracks.parquet")  # after the camera.json files


@dataclass(frozen=True)
class VideoData:
    """One video as the estimators see it: one perception of it and its exact ground truth."""

    name: str                      # sequence id = the video folder's name
    folder: Path                   # rendered folder: rgb/, depth/, masks/, camera.json, tracks.parquet, poses.parquet
    source: str                    # one of SOURCES
    metrics: pd.DataFrame          # perceive_video table: sequence, frame, t, subject, object, m1..m5,
                                   # since_seen_subject/object, rcc, qtc, qdc (exact labels)
    objects: pd.DataFrame          # ObjectRecorder.table()
    points: dict                   # ObjectRecorder.points(): (frame, object) -> world points [<= samples, 3]
    exact: pd.DataFrame            # <folder>/tracks.parquet: exact metrics and labels
    camera: object                 # perception.camera.CameraModel of the first camera


def check_source(source: str) -> None:
    if source not in SOURCES:
        raise QSRKError(f"source: expected one of {list(SOURCES)}, got {source!r}")


@functools.cache
def _file_hash(path: Path, mtime_ns: int) -> str:
    """SHA-256 hex of a file's bytes (memoised per path and modification time: the model is hashed once)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_hash(path) -> str:
    path = Path(path)
    return _file_hash(path, path.stat().st_mtime_ns)


def source_key(source: str) -> str:
    """The cache folder of a perception source (see the module docstring)."""
    check_source(source)
    if source == "true-masks":
        return source
    from perception.segmenter import default_model_path

    key = f"segmenter-{file_hash(default_model_path())[:10]}"
    carry = carry_options(source)
    if carry is None:
        return key
    digest = hashlib.sha256(json.dumps(carry._asdict(), sort_keys=True).encode()).hexdigest()[:8]
    return f"{key}-carry-{digest}"


def carry_options(source: str):
    """The perception.occlusion.CarryOptions a source perceives with, None for no carrying."""
    if not source.startswith("segmenter-carry"):
        return None
    from perception.occlusion import CarryOptions

    if source == "segmenter-carry":
        return CarryOptions()
    return CarryOptions(backward=True, attached=(("hand", "human"),) if source.endswith("-attached") else ())


def video_fingerprint(folder: Path) -> str:
    """A hash of the files that define what perception of the video folder means (cameras, objects, truth):
    camera.json, or cam*/camera.json of a multi-camera folder, then FINGERPRINT_FILES."""
    folder = Path(folder)
    cameras = (["camera.json"] if (folder / "camera.json").is_file()
               else sorted(p.relative_to(folder).as_posix() for p in folder.glob("*/camera.json")))
    h = hashlib.sha256()
    for name in (*(cameras or ["camera.json"]), *FINGERPRINT_FILES):
        p = Path(folder) / name
        h.update(name.encode())
        h.update(file_hash(p).encode() if p.is_file() else b"-")
    return h.hexdigest()


def cache_folder(folder, source: str, cache_dir) -> Path:
    folder = Path(folder).absolute()
    return Path(cache_dir) / source_key(source) / folder.parent.name / folder.name


def _cache_valid(cache: Path, folder: Path) -> bool:
    if not all((cache / f).is_file() for f in CACHE_FILES):
        return False
    meta = json.loads((cache / "meta.json").read_text())
    return meta.get("fingerprint") == video_fingerprint(folder)


@functools.cache
def _segmenter():
    """The shipped segmenter, loaded once per process."""
    from perception.segmenter import load_default

    return load_default()


def write_points(path: Path, points: dict) -> None:
    """ObjectRecorder.points() as one flat npz (see the module docstring)."""
    keys = sorted(points)
    arrays = [np.asarray(points[k], np.float32).reshape(-1, 3) for k in keys]
    start = np.concatenate([[0], np.cumsum([len(a) for a in arrays])]).astype(np.int64)
    np.savez(path, points=np.concatenate(arrays) if arrays else np.zeros((0, 3), np.float32),
             frame=np.array([k[0] for k in keys], np.int64), object=np.array([k[1] for k in keys], dtype=str),
             start=start)


def read_points(path: Path) -> dict[tuple[int, str], np.ndarray]:
    with np.load(path) as z:
        pts, frame, obj, start = z["points"], z["frame"], z["object"], z["start"]
    return {(int(f), str(o)): pts[start[i]:start[i + 1]] for i, (f, o) in enumerate(zip(frame, obj, strict=True))}


def observe_video(folder, source: str, cache_dir, samples: int = 256) -> Path:
    """Perceive one video folder with one source and cache the result; returns its cache folder.

    A valid cache (see the module docstring) is returned as it is, with no perception work. Top level and
    picklable, so a process pool can map it over videos."""
    check_source(source)
    folder = Path(folder)
    cache = cache_folder(folder, source, cache_dir)
    if _cache_valid(cache, folder):
        return cache
    from perception.objects import ObjectRecorder
    from perception.pairs import pair_set
    from perception.perceive import camera_views, perceive_video

    views = camera_views(folder)
    pairs = pair_set()
    recorder = ObjectRecorder(views, pairs, samples=samples)
    segmenter = _segmenter() if source.startswith("segmenter") else None
    options, carry = None, carry_options(source)
    if carry is not None:
        from perception.perceive import PerceptionOptions

        options = PerceptionOptions(carry=carry)
    metrics = perceive_video(folder, pairs, segmenter, options, views=views, observer=recorder)
    from qsr_kinematics.outputs import atomic_folder

    with atomic_folder(cache) as tmp:  # a stale cache of an earlier rendering is replaced whole
        metrics.to_parquet(tmp / "metrics.parquet", index=False)
        recorder.table().to_parquet(tmp / "objects.parquet", index=False)
        write_points(tmp / "points.npz", recorder.points())
        meta = {"source": source, "source_key": cache.parent.name, "video": str(folder), "samples": samples,
                "frames": int(metrics["frame"].nunique()), "fingerprint": video_fingerprint(folder)}
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
    return cache


def load_video_data(folder, source: str, cache_dir) -> VideoData:
    """The cached perception of one video (made first when missing or stale) with its exact tracks and camera."""
    from perception.perceive import camera_views
    from qsr_kinematics.tracks import read_tracks

    folder = Path(folder)
    cache = observe_video(folder, source, cache_dir)
    return VideoData(name=folder.name, folder=folder, source=source,
                     metrics=pd.read_parquet(cache / "metrics.parquet"),
                     objects=pd.read_parquet(cache / "objects.parquet"),
                     points=read_points(cache / "points.npz"),
                     exact=read_tracks(folder / "tracks.parquet"),
                     camera=camera_views(folder)[0].camera)


def observe_all(folders, source: str, cache_dir, jobs: int = 1, progress: bool = True,
                scheduler=None) -> list[VideoData]:
    """Every video's VideoData for one source: the uncached videos perceived first (perception.parallel.map_videos:
    serially, in `jobs` processes, or on a Dask scheduler), then all loaded from the cache."""
    check_source(source)
    if not isinstance(jobs, int) or isinstance(jobs, bool) or jobs < 1:
        raise QSRKError(f"jobs: expected an integer >= 1, got {jobs!r}")
    folders = [Path(f) for f in folders]
    names = [f.name for f in folders]
    if len(set(names)) != len(names):
        raise QSRKError(f"video folders: their names are the sequence ids and must differ, got {names}")
    todo = [f for f in folders if not _cache_valid(cache_folder(f, source, cache_dir), f)]
    if todo:
        from perception.parallel import map_videos

        map_videos(functools.partial(observe_video, source=source, cache_dir=str(cache_dir)), todo,
                   min(jobs, len(todo)), scheduler, progress, desc=f"perceive ({source})")
    return [load_video_data(f, source, cache_dir) for f in folders]


def both_seen(metrics: pd.DataFrame) -> np.ndarray:
    """Per row [N] of a perceived metric table: whether both objects of the pair are seen in that frame
    (since_seen_subject == since_seen_object == 0; NaN = not seen yet counts as unseen)."""
    missing = [c for c in ("since_seen_subject", "since_seen_object") if c not in metrics.columns]
    if missing:
        raise QSRKError(f"metrics: missing column(s) {missing} (a perceived table from perceive_video has them)")
    return ((metrics["since_seen_subject"] == 0) & (metrics["since_seen_object"] == 0)).to_numpy()
