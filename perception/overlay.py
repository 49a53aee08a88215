"""Annotated frames for a person to look at: masks, object names and the current relations of chosen pairs.

Each frame: the colour image with every tracked object's mask tinted in its own colour and outlined, its name at
the mask's top, and a panel listing, for each chosen (subject, object) pair, its RCC / QTC / QDC relation at that
frame (from a relation table: a prediction of `qsrk filter/smooth/viterbi`, a labelled track table, or the
thresholds of the metrics) - "?" where the table has nothing. Written as a GIF (Pillow) or a video (.mp4, .avi;
OpenCV's VideoWriter).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from tqdm import tqdm

from qsr_kinematics.errors import QSRKError
from qsr_kinematics.outputs import atomic_output

from .pairs import PairSet
from .perceive import camera_views, tracked_frames

RELATIONS = ("rcc", "qtc", "qdc")
VIDEO_CODECS = {".mp4": "mp4v", ".avi": "MJPG"}
PANEL_LINE = 18  # pixels per text line of the panel


def object_colours(names: Iterable[str]) -> dict[str, tuple[int, int, int]]:
    """A distinct, stable RGB colour per object (golden-angle hues)."""
    out = {}
    for i, name in enumerate(names):
        hsv = np.uint8([[[int(i * 137.508 / 2) % 180, 200, 255]]])  # OpenCV hue: degrees / 2
        out[name] = tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])
    return out


def relation_lookup(relations: pd.DataFrame | None, sequence: str) -> dict[tuple[int, str, str], tuple]:
    """(frame, subject, object) -> (rcc, qtc, qdc) strings from a relation table's rows of one sequence."""
    if relations is None:
        return {}
    df = relations[relations["sequence"].astype(str) == sequence]
    if "frame" not in df.columns:
        raise QSRKError("relations: expected a 'frame' column (the tables of qsrk perceive have one)")
    cols = [c if c in df.columns else None for c in RELATIONS]
    values = [df[c].fillna("").astype(str).to_numpy() if c else np.full(len(df), "") for c in cols]
    keys = zip(df["frame"].to_numpy(), df["subject"].astype(str), df["object"].astype(str), strict=True)
    return {(int(f), s, o): tuple(v[i] for v in values) for i, (f, s, o) in enumerate(keys)}


def draw_frame(rgb: np.ndarray, masks: dict[str, np.ndarray], colours: dict[str, tuple],
               lines: list[str], alpha: float = 0.45) -> np.ndarray:
    """One annotated frame: uint8 [H + panel, W, 3] RGB."""
    img = rgb.astype(np.float32)
    for name, mask in masks.items():
        colour = np.array(colours[name], np.float32)
        img[mask] = (1 - alpha) * img[mask] + alpha * colour
    img = img.clip(0, 255).astype(np.uint8)
    for name, mask in masks.items():
        contours, _ = cv2.findContours(mask.view(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, colours[name], 1)
        x, y, w, _ = cv2.boundingRect(mask.view(np.uint8))
        org = (int(x), max(int(y) - 4, 12))
        cv2.putText(img, name, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, name, org, cv2.FONT_HERSHEY_SIMPLEX, 0.45, colours[name], 1, cv2.LINE_AA)
    panel = np.full((PANEL_LINE * len(lines) + 8, img.shape[1], 3), 24, np.uint8)
    for i, text in enumerate(lines):
        cv2.putText(panel, text, (6, PANEL_LINE * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (235, 235, 235), 1,
                    cv2.LINE_AA)
    return np.concatenate([img, panel], axis=0)


def overlay_frames(video_dir, pairs: PairSet, show: list[tuple[str, str]], relations: pd.DataFrame | None,
                   segmenter=None, every: int = 1, max_frames: int | None = None,
                   progress: bool = False) -> Iterator[np.ndarray]:
    """Annotated frames (uint8 RGB) of one video folder's first camera; see the module docstring.

    progress: a tqdm bar (stderr) over the output frames."""
    unknown = [p for p in show if p not in pairs.pairs]
    if unknown:
        raise QSRKError(f"pairs to show: {[list(p) for p in unknown]} are not among the pairs "
                        f"{[list(p) for p in pairs.pairs]}")
    views = camera_views(video_dir)[:1]
    name = Path(video_dir).name
    lookup = relation_lookup(relations, name)
    colours = object_colours(pairs.names)
    times = views[0].times
    total = len(range(0, len(times), every))
    total = total if max_frames is None else min(total, max_frames)
    written = 0
    # disable=None: tqdm draws the bar on a terminal only, so logs and captured stderr stay one line per error
    with tqdm(total=total, unit="frame", desc=f"overlay {name}", disable=None if progress else True) as bar:
        for k, (frame,) in enumerate(tracked_frames(views, pairs.objects, segmenter, keep_rgb=True)):
            if k % every:
                continue
            lines = [f"{name}  frame {k}  t = {times[k]:.2f} s"]
            for s, o in show:
                rcc, qtc, qdc = (v or "?" for v in lookup.get((k, s, o), ("", "", "")))
                lines.append(f"{s} - {o}:  RCC {rcc}   QTC ({qtc})   QDC {qdc}")
            yield draw_frame(frame.rgb, frame.masks, colours, lines)
            bar.update(1)
            written += 1
            if max_frames is not None and written >= max_frames:
                return


def write_animation(frames: Iterable[np.ndarray], path, fps: float) -> int:
    """Write RGB frames to a .gif (Pillow) or .mp4 / .avi (OpenCV); returns the number of frames written.

    Frames are encoded as they arrive. The file is written to a temporary file next to its final name and
    renamed at the end; an error or an interruption removes it (qsr_kinematics.outputs.atomic_output)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix != ".gif" and suffix not in VIDEO_CODECS:
        raise QSRKError(f"{path}: expected a .gif, .mp4 or .avi file name, got {suffix or 'no suffix'!r}")
    if not fps > 0:
        raise QSRKError(f"fps: expected a number > 0, got {fps!r}")
    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise QSRKError(f"{path}: no frames to write")
    with atomic_output(path) as tmp:
        if suffix == ".gif":
            return _write_gif(first, frames, tmp, fps)
        return _write_video(first, frames, tmp, fps, VIDEO_CODECS[suffix], path)


def _write_gif(first: np.ndarray, rest: Iterator[np.ndarray], tmp: Path, fps: float) -> int:
    from PIL import Image

    count = 1

    def images():  # Pillow takes the frames as an iterator: each is converted as it is drawn
        nonlocal count
        for f in rest:
            count += 1
            yield Image.fromarray(f)

    Image.fromarray(first).save(tmp, format="GIF", save_all=True, append_images=images(),
                                duration=int(round(1000 / fps)), loop=0, optimize=False)
    return count


def _write_video(first: np.ndarray, rest: Iterator[np.ndarray], tmp: Path, fps: float, codec: str, path) -> int:
    h, w = first.shape[:2]
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*codec), fps, (w, h))
    if not writer.isOpened():
        raise QSRKError(f"{path}: OpenCV cannot write {path.suffix.lower()} video here; use a .gif")
    count = 0
    try:
        for f in itertools.chain([first], rest):
            writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
            count += 1
    finally:
        writer.release()  # also on an interruption: the writer lets go of the temporary before it is removed
    return count
