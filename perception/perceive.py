"""RGB-D video folders -> the metric-track table: segment (or read masks), track, clouds, metrics.

Per frame and camera: instance masks (the ONNX segmenter, or a masks/ folder of instance-id PNGs computed
elsewhere) -> one identity per declared object (`tracking.Tracker`) -> cleaned world-frame point clouds
(`clouds.frame_clouds`), stitched over the cameras -> m1 of every pair and each object's centroid. After the
last frame: m2..m5 from the centroid tracks (`metrics.pair_rates`, causal). An object with fewer than
min_points points in a frame is unseen there: its pairs' metrics are NaN (nothing is invented), unless the
carry-forward option (`PerceptionOptions.carry`, perception.occlusion) measures it at its last cloud while nothing
that moves touches it (and, with CarryOptions.backward, offline, at its next cloud where that one was already
there). Columns since_seen_subject / since_seen_object: frames since each object of the pair was
last seen (0 = seen in this frame, NaN = not seen yet), with or without carrying; visibility: the pair's
seen / unseen / never_seen from them (perception.occlusion.visibility), the observed column of the visibility
presets (`qsrk fit --spec qsrnet-calculi-visibility` reads it straight from this table).

A video folder is one camera (rgb/, depth/, camera.json; see perception.video) or several synchronised calibrated
cameras as subfolders (cam0/, cam1/, ... each laid out as one camera; frames matched by index, times from the
first). Label columns (rcc, qtc, qdc) of a <video>/tracks.parquet are carried over when present.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import pandas as pd

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.tracks import read_tracks

from .camera import stitch
from .clouds import CloudOptions, check_cloud_options, frame_clouds
from .decoders import Detection
from .metrics import CloudIndex, RateOptions, check_rate_options, pair_rates, savgol_velocity
from .occlusion import (
    CarryOptions,
    carry_backward,
    carry_step,
    check_carry_options,
    initial_carry_state,
    last_seen_index,
    next_seen_index,
    steps_since_seen,
    visibility,
)
from .pairs import PAPER_PAIRS, PairSet, pair_set
from .parallel import check_parallel, map_videos
from .tracking import Tracker, TrackerOptions
from .video import VideoFolder

LABEL_COLUMNS = ("rcc", "qtc", "qdc")


class PerceptionOptions(NamedTuple):
    """carry: carry vanished objects' last clouds forward (perception.occlusion), None = off (the default)."""

    clouds: CloudOptions = CloudOptions()
    rates: RateOptions = RateOptions()
    tracker: TrackerOptions = TrackerOptions()
    min_points: int = 5
    carry: CarryOptions | None = None


def detections_from_ids(ids: np.ndarray, names: dict[int, str]) -> list[Detection]:
    """Instance-id image [H, W] (0 = background) -> one detection per id present (class = its name)."""
    out = []
    present = np.flatnonzero(np.bincount(ids.ravel())) if ids.size else np.zeros(0, int)
    for i in present[present != 0]:
        mask = ids == i
        x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
        out.append(Detection(names.get(int(i), str(int(i))), 1.0, mask, np.array([x, y, x + w, y + h], float)))
    return out


def camera_views(path) -> list[VideoFolder]:
    """The cameras of one video folder: itself, or its subfolders that are camera folders (sorted)."""
    path = Path(path)
    if (path / "rgb").is_dir():
        return [VideoFolder(path)]
    subs = sorted(p for p in path.iterdir() if p.is_dir() and (p / "rgb").is_dir()) if path.is_dir() else []
    if not subs:
        if not path.is_dir():
            raise QSRKError(f"{path}: video folder not found")
        raise QSRKError(f"{path}: not a video folder (expected rgb/, depth/ and camera.json, or camera subfolders)")
    views = [VideoFolder(p, shared=path) for p in subs]
    n = {len(v) for v in views}
    if len(n) > 1:
        raise QSRKError(f"{path}: camera subfolders have different frame counts {[len(v) for v in views]}")
    return views


def _labels(path: Path) -> tuple[str, pd.DataFrame] | None:
    """The label columns of <path>/tracks.parquet with their row key ("frame", else "t"), or None."""
    gt = path / "tracks.parquet"
    if not gt.is_file():
        return None
    df = read_tracks(gt)
    cols = [c for c in LABEL_COLUMNS if c in df.columns]
    if not cols:
        return None
    key = "frame" if "frame" in df.columns else "t"
    return key, df[[key, "subject", "object", *cols]]


class TrackedFrame(NamedTuple):
    """One camera's frame after segmentation and tracking: masks per seen object (bool [H, W]), depth [H, W]."""

    masks: dict[str, np.ndarray]
    depth_m: np.ndarray
    rgb: np.ndarray | None


def tracked_frames(views: list[VideoFolder], objects: dict[str, str], segmenter=None,
                   tracker_options: TrackerOptions | None = None, keep_rgb: bool = False):
    """Yield, per frame, one TrackedFrame per camera: detections (the segmenter's, or the masks/ folder's
    instance ids when segmenter is None) assigned to the declared objects by one Tracker per camera."""
    if segmenter is None:
        for v in views:
            if v.mask_files is None:
                raise QSRKError(f"{v.path / 'masks'}: folder not found (no segmenter given, so masks are read)")
    trackers = [Tracker(objects, tracker_options) for _ in views]
    for k in range(len(views[0])):
        out = []
        for v, tracker in zip(views, trackers, strict=True):
            if segmenter is not None or keep_rgb:
                rgb, depth = v.frame(k)
            else:
                rgb, depth = None, v.depth_m(k)
            if segmenter is not None:
                dets = segmenter.segment(rgb, depth, source=str(v.rgb_files[k]))
            else:
                ids = v.masks(k)
                if ids.shape != depth.shape:
                    raise QSRKError(f"{v.mask_files[k]}: mask is {ids.shape[1]} x {ids.shape[0]} but the depth "
                                    f"{v.depth_files[k]} is {depth.shape[1]} x {depth.shape[0]}")
                dets = detections_from_ids(ids, v.instance_names)
            masks = {n: m for n, m in tracker.update(dets).items() if m is not None}
            out.append(TrackedFrame(masks, depth, rgb if keep_rgb else None))
        yield out


def seen_clouds(views: list[VideoFolder], frame: list[TrackedFrame], pairs: PairSet,
                options: PerceptionOptions) -> dict[str, np.ndarray]:
    """One frame's world-frame cloud [N, 3] of each seen object: clouds per camera, stitched, objects with fewer
    than min_points points dropped (unseen)."""
    per_view = [frame_clouds(v.camera, f.masks, f.depth_m, options.clouds) for v, f in zip(views, frame, strict=True)]
    clouds = {n: stitch([c[n] for c in per_view if n in c]) for n in pairs.names}
    return {n: c for n, c in clouds.items() if len(c) >= options.min_points}


def cloud_metrics(clouds: dict[str, np.ndarray], pairs: PairSet) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """m1 per pair [P] (NaN where an object has no cloud) and the centroid [3] of each object with a cloud."""
    index = CloudIndex(clouds)
    m1 = np.array([index.min_distance(s, o) for s, o in pairs.pairs])
    return m1, {n: index.centroid(n) for n in clouds}


def frame_metrics(views: list[VideoFolder], frame: list[TrackedFrame], pairs: PairSet,
                  options: PerceptionOptions) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """One frame's m1 per pair [P] (NaN where an object is unseen) and the centroid [3] of each seen object
    (`seen_clouds`, then `cloud_metrics`; no carrying)."""
    return cloud_metrics(seen_clouds(views, frame, pairs, options), pairs)


def perceive_video(path, pairs: PairSet, segmenter=None, options: PerceptionOptions | None = None,
                   progress: Callable[[int], None] | None = None,
                   views: list[VideoFolder] | None = None,
                   observer: Callable[[int, float, list[TrackedFrame], dict[str, np.ndarray]], None] | None = None,
                   ) -> pd.DataFrame:
    """The metric-track table of one video folder (one or several cameras); see the module docstring.

    segmenter: a perception.segmenter.Segmenter, or None to read each camera's masks/ folder;
    views: the folder's `camera_views`, when the caller has opened them already;
    observer: called per frame as observer(frame index, time, tracked frames, seen clouds) before any carrying,
    e.g. a perception.objects.ObjectRecorder that keeps what box- and shape-based estimators need."""
    options = options or PerceptionOptions()
    check_cloud_options(options.clouds)
    check_rate_options(options.rates)
    if options.carry is not None:
        check_carry_options(options.carry)
    path = Path(path)
    views = views if views is not None else camera_views(path)
    times = views[0].times

    def frames():
        for k, frame in enumerate(tracked_frames(views, pairs.objects, segmenter, options.tracker)):
            clouds = seen_clouds(views, frame, pairs, options)
            if observer is not None:
                observer(k, float(times[k]), frame, clouds)
            yield clouds
            if progress is not None:
                progress(1)

    df = metric_tracks(frames(), times, pairs, options, path.name)
    found = _labels(path)
    if found is not None:
        key, labels = found
        df = df.merge(labels, on=[key, "subject", "object"], how="left", validate="one_to_one")
        for c in LABEL_COLUMNS:
            if c in df.columns:
                df[c] = df[c].fillna("").astype(str)
    return df


def metric_tracks(seen_frames: Iterable[dict[str, np.ndarray]], times: np.ndarray, pairs: PairSet,
                  options: PerceptionOptions, sequence: str) -> pd.DataFrame:
    """The metric-track table (no label columns) from each frame's seen clouds ({name: [N, 3]}, as `seen_clouds`
    gives them; consumed one frame at a time) at times [T] (s): carrying (options.carry), m1, the centroid
    tracks, m2..m5 (`metrics.pair_rates`), the since_seen and visibility columns. Rows frame-major, P per frame."""
    T = len(times)
    names = pairs.names
    P = len(pairs.pairs)
    m1 = np.full((T, P), np.nan)
    centres = {n: np.full((T, 3), np.nan) for n in names}
    seen = {n: np.zeros(T, bool) for n in names}
    state = initial_carry_state()
    agents = {n for n, c in pairs.objects.items() if options.carry is not None and c in options.carry.agents}
    fixtures = {n for n, c in pairs.objects.items() if options.carry is not None and c in options.carry.fixtures}
    attached = attached_objects(pairs, options.carry)
    backward = options.carry is not None and options.carry.backward
    kept_seen, kept_used = [], []   # every frame's clouds, for the reverse pass (backward only)
    for k, clouds in enumerate(seen_frames):
        for n in clouds:
            seen[n][k] = True
        if backward:
            kept_seen.append(clouds)
        if options.carry is not None:
            clouds, _, state = carry_step(state, clouds, float(times[k]), options.carry, agents, fixtures, attached)
        if backward:
            kept_used.append(clouds)
        m1[k], measured = cloud_metrics(clouds, pairs)
        for n, c in measured.items():
            centres[n][k] = c
    if backward:
        carried_back = carry_backward(kept_seen, times[:len(kept_seen)], options.carry, agents, fixtures,
                                      attached)
        last_seen = {n: last_seen_index(seen[n][:len(kept_seen)]) for n in attached}
        next_seen = {n: next_seen_index(seen[n][:len(kept_seen)]) for n in attached}
        for k, back in enumerate(carried_back):
            # an object with a cloud forward (seen or carried) keeps it; the reverse pass fills the rest
            changed = {n: c for n, c in back.items() if n not in kept_used[k]}
            for n in attached.keys() & back.keys() & kept_used[k].keys():
                if not seen[n][k]:  # carried with its body both ways: its offset from the body interpolated
                    j, l_ = last_seen[n][k], next_seen[n][k]
                    w = (times[k] - times[j]) / (times[l_] - times[j])
                    ahead = kept_used[k][n]
                    changed[n] = ahead + w * (back[n].mean(axis=0) - ahead.mean(axis=0))
            if changed:
                m1[k], measured = cloud_metrics({**kept_used[k], **changed}, pairs)
                for n, c in measured.items():
                    centres[n][k] = c
    vel = None
    if options.rates.method == "savgol":
        vel = {n: savgol_velocity(times, centres[n], options.rates.window, options.rates.order) for n in names}
    rates = np.stack([pair_rates(times, centres[s], centres[o], options.rates,
                                 None if vel is None else (vel[s], vel[o])) for s, o in pairs.pairs], axis=1)
    since = {n: steps_since_seen(seen[n]) for n in names}
    df = pd.DataFrame({
        "sequence": sequence,
        "frame": np.repeat(np.arange(T), P).astype(np.int64),
        "t": np.repeat(times, P),
        "subject": np.tile([s for s, _ in pairs.pairs], T),
        "object": np.tile([o for _, o in pairs.pairs], T),
        "m1": m1.reshape(-1),
        **{f"m{i + 2}": rates[:, :, i].reshape(-1) for i in range(4)},
        "since_seen_subject": np.stack([since[s] for s, _ in pairs.pairs], axis=1).reshape(-1),
        "since_seen_object": np.stack([since[o] for _, o in pairs.pairs], axis=1).reshape(-1),
    })
    df["visibility"] = visibility(df["since_seen_subject"], df["since_seen_object"])
    return df


def attached_objects(pairs: PairSet, carry: CarryOptions | None) -> dict[str, str]:
    """Part object -> its body object, from carry.attached's (part class, body class) pairs: every object of a
    part class goes with the one object of the body class. QSRKError when a class names no object of the pairs,
    or the body class several (which body would a part follow?)."""
    out: dict[str, str] = {}
    if carry is None:
        return out
    classes = sorted(set(pairs.objects.values()))
    for part, body in carry.attached:
        parts = [n for n, c in pairs.objects.items() if c == part]
        bodies = [n for n, c in pairs.objects.items() if c == body]
        for cls, found in ((part, parts), (body, bodies)):
            if not found:
                raise QSRKError(f"carry attached ({part}, {body}): no object of class {cls!r} in the pairs "
                                f"(their classes: {classes})")
        if len(bodies) > 1:
            raise QSRKError(f"carry attached ({part}, {body}): expected one object of class {body!r} to follow, "
                            f"the pairs have {len(bodies)}: {bodies}")
        out.update({n: bodies[0] for n in parts})
    return out


def perceive(video_dirs: Sequence, pairs: PairSet | None = None, segmenter=None,
             options: PerceptionOptions | None = None, progress: bool = True, jobs: int = 1,
             scheduler=None) -> pd.DataFrame:
    """Several video folders -> one track table (sequence = folder name, rows in the folders' order).

    jobs / scheduler: where the videos run (perception.parallel.map_videos): serially (the default), in `jobs`
    processes, or on Dask ("local", a scheduler address or a distributed.Client); the table is the same.
    progress: a bar over videos."""
    if not video_dirs:
        raise QSRKError("video folders: expected at least one, got none")
    names = [Path(v).name for v in video_dirs]
    if len(set(names)) != len(names):
        raise QSRKError(f"video folders: their names are the sequence ids and must differ, got {names}")
    check_parallel(jobs, scheduler)
    for v in video_dirs:  # every folder is checked before any video is worked on
        camera_views(v)
    if pairs is None:
        classes = segmenter.card.object_classes if segmenter is not None else None
        pairs = pair_set(PAPER_PAIRS, classes=classes, source="the default pairs (the paper's Table I)")
    if options is not None and options.carry is not None:
        attached_objects(pairs, check_carry_options(options.carry))
    task = functools.partial(perceive_video, pairs=pairs, segmenter=segmenter, options=options)
    tables = map_videos(task, list(video_dirs), jobs, scheduler, progress, desc="perceive")
    return pd.concat(tables, ignore_index=True)
