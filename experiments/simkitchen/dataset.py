"""Writing SimKitchen videos to disk (layout in docs/simkitchen.md).

<out_dir>/
  dataset.json                     parameters and summary
  tracks.parquet                   the 20 pairs' tracks of all videos (long format, qsr_kinematics.tracks)
  <video>/rgb/000000.png ...       RGB (8-bit, 3 channels)
  <video>/depth/000000.png ...     uint16 millimetres, 0 = no reading
  <video>/masks/000000.png ...     uint8 instance id, 0 = background
  <video>/camera.json              intrinsics, extrinsics, depth scale
  <video>/objects.json             instance ids, names, classes, object set, shapes
  <video>/activities.json          the activity script (start / end times)
  <video>/poses.parquet            exact per-frame poses and centroids, visible pixel counts
  <video>/tracks.parquet           this video's tracks
With cameras = 2, rgb/, depth/, masks/ and camera.json are in <video>/cam0/ and <video>/cam1/ instead (the
multi-camera layout perception reads, docs/perception.md); cam0 is the one-camera video's front camera, frame for
frame the same images. poses.parquet's pixels then count both cameras' masks and in_view is "in either view".
Video i is generated from SeedSequence(seed, spawn_key=(i,)): the same whatever the number of videos or workers.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import re
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from qsr_kinematics.calculi import QDC_LABELS, QTC27, RCC5
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.tracks import validate_tracks, write_tracks

from . import scene as S
from .activities import plan_video, sample
from .frames import VideoRenderer
from .groundtruth import PAIRS, centres, tracks_table

LABEL_SETS = {"rcc": RCC5, "qtc": QTC27, "qdc": QDC_LABELS}
PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]  # fast, ~same size as default


def check_params(videos=20, seed=0, object_set="A", fps=4.0, width=640, height=480, duration=30.0, cameras=1,
                 depth_noise=1.0) -> None:
    """Raise QSRKError naming the field, the expected and the actual value."""
    def is_int(v):
        return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

    if not is_int(videos) or videos < 1:
        raise QSRKError(f"videos: expected an integer >= 1, got {videos!r}")
    if not is_int(seed) or seed < 0:
        raise QSRKError(f"seed: expected an integer >= 0, got {seed!r}")
    if object_set not in S.OBJECT_SETS:
        raise QSRKError(f"object_set: expected one of {list(S.OBJECT_SETS)}, got {object_set!r}")
    if not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise QSRKError(f"fps: expected a number > 0, got {fps!r}")
    for name, v in (("width", width), ("height", height)):
        if not is_int(v) or v < 16 or v > 4096:
            raise QSRKError(f"{name}: expected an integer in [16, 4096], got {v!r}")
    if not isinstance(duration, (int, float)) or not math.isfinite(duration) or duration <= 0:
        raise QSRKError(f"duration: expected seconds > 0, got {duration!r}")
    if int(round(duration * fps)) < 2:
        raise QSRKError(f"duration * fps: expected at least 2 frames, got {duration} s * {fps} Hz")
    if not is_int(cameras) or not 1 <= cameras <= len(S.CAMERA_POSES):
        raise QSRKError(f"cameras: expected an integer in [1, {len(S.CAMERA_POSES)}], got {cameras!r}")
    if not isinstance(depth_noise, (int, float)) or not math.isfinite(depth_noise) or depth_noise < 0:
        raise QSRKError(f"depth_noise: expected a factor >= 0 on the sensor's depth noise, got {depth_noise!r}")


def video_name(object_set: str, seed: int, index: int) -> str:
    return f"simkitchen_{object_set}_s{seed}_{index:03d}"


# The dataset.json fields that fix a rendering (the video count aside: video i does not depend on it), and the
# values of those added later, for sets rendered before they existed.
RENDER_FIELDS = ("object_set", "seed", "fps", "width", "height", "duration", "cameras", "depth_noise")
RENDER_DEFAULTS = {"cameras": 1, "depth_noise": 1.0}


def render_params(object_set: str, seed: int, fps: float, width: int, height: int, duration: float,
                  cameras: int = 1, depth_noise: float = 1.0) -> dict:
    """The RENDER_FIELDS of a request, as dataset.json records them (rendered_videos compares the two)."""
    return {"object_set": object_set, "seed": seed, "fps": float(fps), "width": width, "height": height,
            "duration": float(duration), "cameras": cameras, "depth_noise": float(depth_noise)}


def rendered_videos(out_dir, wanted: dict) -> int:
    """How many videos a finished rendering with the parameters `wanted` (RENDER_FIELDS) holds in out_dir: 0 for
    a missing or empty folder, or one holding only this set's video folders and tracks.parquet (an interrupted
    rendering: dataset.json is written last). QSRKError for a folder that holds a rendering with other
    parameters, or other files: generating there would mix two data sets or write over the user's files."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise QSRKError(f"out_dir: expected a folder, got the file {str(out)!r}")
    summary_path = out / "dataset.json"
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        for name in RENDER_FIELDS:
            found = summary.get(name, RENDER_DEFAULTS.get(name))
            if found != wanted[name]:
                raise QSRKError(f"{summary_path}: {name}: expected {wanted[name]!r} for this video set, got "
                                f"{found!r} (a SimKitchen data set of other parameters; writing it would mix two "
                                "data sets); remove the folder or choose another one")
        return int(summary.get("videos", 0))
    if out.is_dir():
        pattern = re.compile(rf"simkitchen_{re.escape(wanted['object_set'])}_s{wanted['seed']}_\d{{3}}")
        foreign = sorted(p.name for p in out.iterdir() if p.name != "tracks.parquet"
                         and not (p.is_dir() and pattern.fullmatch(p.name)))
        if foreign:
            shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
            raise QSRKError(f"out_dir: expected a new or empty folder (or one SimKitchen data set of these "
                            f"parameters), got {str(out)!r}, which holds {shown}; choose another folder")
    return 0


def video_rngs(seed: int, index: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(script rng, rendering rng) of video `index`."""
    ss = np.random.SeedSequence(seed, spawn_key=(index,))
    a, b = ss.spawn(2)
    return np.random.default_rng(a), np.random.default_rng(b)


def sensor_rng(seed: int, index: int, camera: int) -> np.random.Generator:
    """The rendering rng of camera `camera` >= 1 of video `index` (camera 0's is video_rngs' second): its own
    stream, so adding a camera leaves the first camera's images as they were."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)).spawn(2 + camera)[1 + camera])


def simulate_video(seed: int, index: int, object_set: str = "A", fps: float = 4.0, duration: float = 30.0):
    """The script, the frame times t [T] and the sampled states of one video (no rendering)."""
    rng_plan, _ = video_rngs(seed, index)
    script = plan_video(rng_plan, object_set, duration)
    t = np.arange(int(round(duration * fps))) / float(fps)
    return script, t, sample(script, t)


def _objects_json(object_set: str, parts: dict) -> dict:
    inst = []
    for name, iid in S.INSTANCES.items():
        entry = {"id": iid, "name": name, "class": S.CLASSES[name], "tracked": name != "body"}
        if name in parts:
            entry["parts"] = [p._asdict() for p in parts[name]]
        inst.append(entry)
    return {"object_set": object_set, "background_id": 0, "instances": inst,
            "pairs": [list(p) for p in PAIRS], "note": "'human' is the torso; 'body' is head, neck, legs and arms"}


def _poses_table(states: dict, parts: dict, pixels: np.ndarray, in_view: np.ndarray) -> pd.DataFrame:
    """Per frame and tracked instance: pose (x, y, z, yaw; door angle), exact centroid, visibility."""
    T = len(states["t"])
    cen = centres(states, parts)
    rows = []
    fx, fy = (S.FRIDGE_X[0] + S.FRIDGE_X[1]) / 2, (S.FRIDGE_Y[0] + S.FRIDGE_Y[1]) / 2
    tx, ty = (S.TABLE_X[0] + S.TABLE_X[1]) / 2, (S.TABLE_Y[0] + S.TABLE_Y[1]) / 2
    zero, nan = np.zeros(T), np.full(T, np.nan)
    poses = {
        "human": (states["torso"][:, 0], states["torso"][:, 1], zero, states["torso"][:, 2], nan),
        "hand": (states["hand"][:, 0], states["hand"][:, 1], states["hand"][:, 2], zero, nan),
        "refrigerator": (zero + fx, zero + fy, zero, zero, states["door"]),
        "dining_table": (zero + tx, zero + ty, zero, zero, nan),
    }
    for name in S.ITEMS:
        x, y, z, yaw = states[name].T
        poses[name] = (x, y, z, yaw, nan)
    for name, (x, y, z, yaw, ang) in poses.items():
        iid = S.INSTANCES[name]
        rows.append(pd.DataFrame({
            "frame": np.arange(T), "t": states["t"], "name": name, "instance_id": iid, "x": x, "y": y, "z": z,
            "yaw": yaw, "door_angle": ang, "cx": cen[name][:, 0], "cy": cen[name][:, 1], "cz": cen[name][:, 2],
            "pixels": pixels[:, iid], "in_view": in_view[name]}))
    return pd.concat(rows, ignore_index=True).sort_values(["frame", "instance_id"], kind="stable")


def _in_view(cen: np.ndarray, cam: S.Camera) -> np.ndarray:
    """Whether centroids [T, 3] project inside the image in front of the camera [T]."""
    pc = (cen - cam.C) @ cam.R_wc
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cam.cx + cam.fx * pc[:, 0] / pc[:, 2]
        v = cam.cy + cam.fy * pc[:, 1] / pc[:, 2]
    return (pc[:, 2] > 0.1) & (u >= 0) & (u <= cam.width - 1) & (v >= 0) & (v <= cam.height - 1)


def generate_video(out_dir, index: int, seed: int = 0, object_set: str = "A", fps: float = 4.0, width: int = 640,
                   height: int = 480, duration: float = 30.0, cameras: int = 1, depth_noise: float = 1.0,
                   progress=None) -> dict:
    """Render and write one video; returns {"name", "frames", "tracks" (DataFrame)}.

    cameras: 1 or 2 calibrated cameras (see the module docstring); depth_noise: a factor on the depth sensor's
    noise sigma (1 = the default sensor). progress: optional callable(n_frames_done) for a progress bar."""
    name = video_name(object_set, seed, index)
    vdir = Path(out_dir) / name
    cam_dirs = [vdir] if cameras == 1 else [vdir / f"cam{c}" for c in range(cameras)]
    for cdir in cam_dirs:
        for sub in ("rgb", "depth", "masks"):
            (cdir / sub).mkdir(parents=True, exist_ok=True)
    script, t, states = simulate_video(seed, index, object_set, fps, duration)
    _, rng_render = video_rngs(seed, index)
    first = VideoRenderer(width, height, rng_render, depth_noise=depth_noise)
    renderers = [first] + [VideoRenderer(width, height, sensor_rng(seed, index, c), camera=c,
                                         look=(first.materials, first.light), depth_noise=depth_noise)
                           for c in range(1, cameras)]
    T = len(t)
    pixels = np.zeros((T, 16), np.int64)
    for k in range(T):
        for renderer, cdir in zip(renderers, cam_dirs, strict=True):
            fr = renderer.render_state(states, k, script.parts)
            stem = f"{k:06d}.png"
            cv2.imwrite(str(cdir / "rgb" / stem), cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR), PNG)
            cv2.imwrite(str(cdir / "depth" / stem), fr.depth, PNG)
            cv2.imwrite(str(cdir / "masks" / stem), fr.mask, PNG)
            pixels[k] += np.bincount(fr.mask.ravel(), minlength=16)[:16]
        if progress is not None:
            progress(1)
    tracks = tracks_table(name, states, script.parts)
    validate_tracks(tracks, label_sets=LABEL_SETS, source=name)
    write_tracks(tracks, vdir / "tracks.parquet")
    in_view = {k: np.any([_in_view(c, r.cam) for r in renderers], axis=0)
               for k, c in centres(states, script.parts).items()}
    write_tracks(_poses_table(states, script.parts, pixels, in_view), vdir / "poses.parquet")
    for renderer, cdir in zip(renderers, cam_dirs, strict=True):
        cam_json = {**renderer.cam.to_dict(), "fps": float(fps), "frames": T, "duration": float(duration),
                    "depth_noise": float(depth_noise)}
        (cdir / "camera.json").write_text(json.dumps(cam_json, indent=1))
    (vdir / "objects.json").write_text(json.dumps(_objects_json(object_set, script.parts), indent=1))
    (vdir / "activities.json").write_text(json.dumps([a.to_dict() for a in script.activities], indent=1))
    return {"name": name, "frames": T, "tracks": tracks}


# In a worker process: the queue each rendered frame is reported to (the parent's progress bar), or None.
_FRAMES_DONE = None


def _init_worker(frames_done) -> None:
    global _FRAMES_DONE
    _FRAMES_DONE = frames_done


def _worker(job: dict) -> dict:
    out = generate_video(**job, progress=_FRAMES_DONE.put if _FRAMES_DONE is not None else None)
    out["tracks"] = out["tracks"].to_dict("list")  # cheap to pickle back
    return out


def _run_pool(jobs: list[dict], workers: int, bar) -> list[dict]:
    """generate_video for every job in `workers` processes, in order; the bar advances frame by frame (the
    workers report each frame through a queue) rather than a whole video at a time."""
    import queue

    ctx = mp.get_context("spawn")
    frames_done = ctx.Queue() if bar is not None else None
    with ctx.Pool(workers, initializer=_init_worker, initargs=(frames_done,)) as pool:
        pending = pool.map_async(_worker, jobs, chunksize=1)
        while frames_done is not None and not pending.ready():
            try:
                bar.update(frames_done.get(timeout=0.2))
            except queue.Empty:
                pass
        results = pending.get()
    if bar is not None:  # the frames whose reports were still in the queue when the last video finished
        bar.update(sum(r["frames"] for r in results) - bar.n)
    for res in results:
        res["tracks"] = pd.DataFrame(res["tracks"])
    return results


def generate_dataset(out_dir, videos: int = 20, seed: int = 0, object_set: str = "A", fps: float = 4.0,
                     width: int = 640, height: int = 480, duration: float = 30.0, cameras: int = 1,
                     depth_noise: float = 1.0, progress: bool = True, workers: int | None = None) -> dict:
    """Generate `videos` videos into out_dir (see the module docstring) and return a summary dict:
    out_dir, names, frames, rows, seconds, tracks (path), and the parameters. out_dir: a new or empty folder,
    or one holding a data set of the same rendering parameters (regenerated: video i is the same whatever the
    count); anything else is refused (rendered_videos).

    workers: processes (None = min(cpu count, videos)); the output does not depend on it."""
    check_params(videos, seed, object_set, fps, width, height, duration, cameras, depth_noise)
    out = Path(out_dir)
    wanted = render_params(object_set, seed, fps, width, height, duration, cameras, depth_noise)
    rendered_videos(out, wanted)  # refuses a folder of other files or of another rendering, before any work
    out.mkdir(parents=True, exist_ok=True)
    n_frames = int(round(duration * fps))
    workers = min(os.cpu_count() or 1, videos) if workers is None else int(workers)
    if workers < 1:
        raise QSRKError(f"workers: expected an integer >= 1, got {workers}")
    jobs = [dict(out_dir=str(out), index=i, seed=seed, object_set=object_set, fps=float(fps), width=width,
                 height=height, duration=float(duration), cameras=cameras, depth_noise=float(depth_noise))
            for i in range(videos)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=videos * n_frames, unit="frame", desc=f"simkitchen {object_set}"
                   + (f" ({cameras} cameras)" if cameras > 1 else ""))
    t0 = time.perf_counter()
    results = []
    if workers == 1:
        for job in jobs:
            results.append(generate_video(**job, progress=bar.update if bar else None))
    else:
        results = _run_pool(jobs, workers, bar)
    if bar:
        bar.close()
    tracks = pd.concat([r["tracks"] for r in results], ignore_index=True)
    validate_tracks(tracks, label_sets=LABEL_SETS, source=str(out / "tracks.parquet"))
    write_tracks(tracks, out / "tracks.parquet")
    seconds = time.perf_counter() - t0
    summary = {"out_dir": str(out), "names": [r["name"] for r in results], "videos": videos, "seed": seed,
               "object_set": object_set, "fps": float(fps), "width": width, "height": height,
               "duration": float(duration), "cameras": cameras, "depth_noise": float(depth_noise),
               "frames": int(sum(r["frames"] for r in results)), "rows": len(tracks),
               "tracks": str(out / "tracks.parquet"), "seconds": round(seconds, 2), "workers": workers}
    (out / "dataset.json").write_text(json.dumps(summary, indent=1))
    return summary
