"""Per-frame 2-D bounding boxes -> the metric-track table (docs/tracks.md, "Box tracks").

A box is (x1, y1, x2, y2) in pixels, x1 <= x2, y1 <= y2 (image axes: x right, y down). Per ordered pair
(subject a, object b) and frame:
  m1 = the gap between the rectangles: the Euclidean distance between their closest points, 0 when they touch or
       overlap; with signed_gap=True an overlap gives minus its penetration depth (the shortest translation
       along x or y that separates the boxes), so m1 < 0 measures how deep the boxes overlap;
  m2 = |c_a - c_b| between the box centres; m3..m5 their rates by the core's convention
       (`calculi.centre_rates`, or the causal Savitzky-Golay derivative of `metrics.pair_rates`);
  m6 = area(a & b) / area(a), m7 = area(a & b) / area(b): the share of the subject's / object's box that the
       other box covers (0..1; NaN for a box of zero area).
Pixels by default. With a camera (camera.json) and depth frames, each box centre is lifted to 3-D at the
median valid depth inside its box (metres, world frame), m2..m5 come from those 3-D centres, and m1 is the
pixel gap converted to metres at the pair's depth z = mean of the two boxes' depths: each axis gap times
z / fx (x) or z / fy (y). That treats the gap as lying in one fronto-parallel plane at depth z: an
approximation, exact only when both boxes are at the same depth. m6 / m7 stay image-area ratios.

The geometry is in small functions (`rectangle_axis_gaps`, `rectangle_gap`, `box_coverage`, `box_depth`,
`lift_centre`) so that other code (e.g. a 2-D bounding-box baseline) can reuse it.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from qsr_kinematics.errors import QSRKError, input_file, shown
from qsr_kinematics.tracks import read_csv_table

from .camera import CameraModel
from .metrics import RateOptions, check_rate_options, pair_rates, savgol_velocity
from .pairs import PairSet, pair_set

BOX_COLUMNS = ("sequence", "frame", "t", "object", "x1", "y1", "x2", "y2")
BOX_METRICS = ("m1", "m2", "m3", "m4", "m5", "m6", "m7")
LABEL_KEYS = ("sequence", "frame", "subject", "object")
UNKNOWN_LABELS = ("error", "drop")
DEPTH_SUFFIXES = (".png", ".tif", ".tiff")


# ---- geometry: boxes are arrays [..., 4] of (x1, y1, x2, y2) ------------------------------------------------
def rectangle_axis_gaps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-axis gaps [..., 2] = (gx, gy) between boxes a and b [..., 4].

    gx = max(a.x1 - b.x2, b.x1 - a.x2): the free space between the boxes along x when > 0; when <= 0, minus the
    shortest shift along x that separates them (their x-intervals overlap). Same for y."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    gx = np.maximum(a[..., 0] - b[..., 2], b[..., 0] - a[..., 2])
    gy = np.maximum(a[..., 1] - b[..., 3], b[..., 1] - a[..., 3])
    return np.stack([gx, gy], axis=-1)


def gap_from_axis_gaps(gaps: np.ndarray, signed: bool = False) -> np.ndarray:
    """The rectangle gap [...] from per-axis gaps [..., 2]: hypot(max(gx, 0), max(gy, 0)) (0 when touching or
    overlapping); signed: where both gx, gy < 0 (the boxes share area) max(gx, gy) = minus the penetration
    depth, the signed distance of two axis-aligned boxes."""
    gaps = np.asarray(gaps, dtype=float)
    outside = np.maximum(gaps, 0.0)
    gap = np.hypot(outside[..., 0], outside[..., 1])
    if signed:
        overlap = (gaps[..., 0] < 0) & (gaps[..., 1] < 0)
        gap = np.where(overlap, gaps.max(axis=-1), gap)
    return gap


def rectangle_gap(a: np.ndarray, b: np.ndarray, signed: bool = False) -> np.ndarray:
    """m1 [...] of boxes a, b [..., 4]: the Euclidean gap (0 when they touch or overlap; see gap_from_axis_gaps
    for signed=True). NaN where a coordinate is NaN."""
    return gap_from_axis_gaps(rectangle_axis_gaps(a, b), signed)


def box_area(a: np.ndarray) -> np.ndarray:
    """Area [...] of boxes [..., 4]: (x2 - x1) (y2 - y1)."""
    a = np.asarray(a, dtype=float)
    return (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])


def intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Area [...] of the intersection of boxes a, b [..., 4] (0 when disjoint or only touching)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    w = np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0])
    h = np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1])
    return np.maximum(w, 0.0) * np.maximum(h, 0.0)


def box_coverage(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The share [...] of box a's area that box b covers, area(a & b) / area(a) in [0, 1]; NaN when area(a) = 0."""
    area = box_area(a)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(area > 0, intersection_area(a, b) / np.where(area > 0, area, 1.0), np.nan)


def box_centres(a: np.ndarray) -> np.ndarray:
    """Centres [..., 2] = ((x1 + x2) / 2, (y1 + y2) / 2) of boxes [..., 4]."""
    a = np.asarray(a, dtype=float)
    return np.stack([(a[..., 0] + a[..., 2]) / 2, (a[..., 1] + a[..., 3]) / 2], axis=-1)


def box_depth(box: np.ndarray, depth_m: np.ndarray) -> float:
    """Median of the valid depths (> 0, finite; metres) of the pixels inside a box [4], NaN when none.

    Pixel (u, v) covers [u, u + 1) x [v, v + 1); the box holds columns floor(x1) .. ceil(x2) - 1 and rows
    floor(y1) .. ceil(y2) - 1 (clipped to the image), so the box (10, 20, 30, 40) holds 20 x 20 pixels."""
    h, w = depth_m.shape
    u0, v0 = max(int(np.floor(box[0])), 0), max(int(np.floor(box[1])), 0)
    u1, v1 = min(int(np.ceil(box[2])), w), min(int(np.ceil(box[3])), h)
    if u1 <= u0 or v1 <= v0:
        return float("nan")
    patch = depth_m[v0:v1, u0:u1]
    valid = patch[np.isfinite(patch) & (patch > 0)]
    return float(np.median(valid)) if valid.size else float("nan")


def lift_centre(centre: np.ndarray, z: np.ndarray, camera: CameraModel) -> np.ndarray:
    """World points [..., 3] of pixel centres (u, v) [..., 2] at depths z [...] (metres along the optical axis):
    camera frame ((u - cx) z / fx, (v - cy) z / fy, z), then camera.to_world. NaN where z is NaN."""
    centre, z = np.asarray(centre, dtype=float), np.asarray(z, dtype=float)
    p = np.stack([(centre[..., 0] - camera.cx) * z / camera.fx, (centre[..., 1] - camera.cy) * z / camera.fy, z],
                 axis=-1)
    return camera.to_world(p.reshape(-1, 3)).reshape(p.shape)


# ---- input tables ----------------------------------------------------------------------------------------
def _row(pos: int) -> str:
    return f"row {pos + 1}"  # 1-based data row, as in the CSV file without its header


def read_boxes(path: str | os.PathLike) -> pd.DataFrame:
    """A boxes table (.csv or .parquet) as written, with sequence and object read as text."""
    return _read_table(path, ("sequence", "object"), "boxes")


def read_box_labels(path: str | os.PathLike) -> pd.DataFrame:
    """A label table (.csv or .parquet): sequence, frame, subject, object and label columns, labels read as text
    (only an empty cell is unlabelled: "NA" or "0" stay labels)."""
    return _read_table(path, None, "labels")


def _read_table(path, text_columns, what: str) -> pd.DataFrame:
    path = input_file(path, f"{what} table")
    suffix = path.suffix.lower()
    try:
        if suffix == ".csv":
            if text_columns is None:  # every column as text; frame is converted when checked
                return pd.read_csv(path, dtype=str, keep_default_na=False, na_values=[""])
            return read_csv_table(path, text_columns)  # an object may be called "NA" or "None"
        if suffix in (".parquet", ".pq"):
            return pd.read_parquet(path)
    except Exception as exc:  # the reader's own message is the useful part
        raise QSRKError(f"{path}: cannot read the {what} table: {' '.join(str(exc).split())}") from exc
    raise QSRKError(f"{path}: expected a .csv or .parquet {what} table, got suffix {suffix!r}")


def _names(df: pd.DataFrame, col: str, source: str) -> np.ndarray:
    values = df[col]
    empty = values.isna().to_numpy() | (values.astype(str).str.strip() == "").to_numpy()
    if empty.any():
        pos = int(np.flatnonzero(empty)[0])
        raise QSRKError(f"{source}: column {col!r}, {_row(pos)}: expected a name, got an empty cell")
    return values.astype(str).to_numpy(dtype=object)


def _numbers(df: pd.DataFrame, col: str, source: str) -> np.ndarray:
    raw = df[col]
    try:
        values = pd.to_numeric(raw, errors="coerce").to_numpy(dtype=float)
    except (TypeError, ValueError):
        raise QSRKError(f"{source}: column {col!r}: expected numbers, got {raw.dtype}") from None
    bad = ~np.isfinite(values)
    if bad.any():
        pos = int(np.flatnonzero(bad)[0])
        raise QSRKError(f"{source}: column {col!r}, {_row(pos)}: expected a finite number, got {shown(raw.iloc[pos])}")
    return values


def _frames(df: pd.DataFrame, source: str) -> np.ndarray:
    values = _numbers(df, "frame", source)
    bad = values != np.round(values)
    if bad.any():
        pos = int(np.flatnonzero(bad)[0])
        raise QSRKError(f"{source}: column 'frame', {_row(pos)}: expected a whole frame number, got "
                        f"{shown(df['frame'].iloc[pos])}")
    return values.astype(np.int64)


def check_boxes(boxes: pd.DataFrame, source: str = "boxes") -> pd.DataFrame:
    """The boxes table checked and typed (sequence, object str; frame int64; t, x1..y2 float64), in its row
    order. Raises QSRKError naming the column, the 1-based row and the value for: a missing column, no rows, an
    empty name, a non-numeric or non-finite number, a fractional frame, x2 < x1 or y2 < y1, a duplicate
    (sequence, frame, object), different t within one frame, t not strictly increasing with the frame."""
    if not isinstance(boxes, pd.DataFrame):
        raise QSRKError(f"{source}: expected a table (DataFrame), got {type(boxes).__name__}")
    for col in BOX_COLUMNS:
        if col not in boxes.columns:
            raise QSRKError(f"{source}: missing column {col!r} (expected {list(BOX_COLUMNS)}; have "
                            f"{list(boxes.columns)})")
    if len(boxes) == 0:
        raise QSRKError(f"{source}: expected at least one box, got no rows")
    b = boxes.reset_index(drop=True)
    out = pd.DataFrame({"sequence": _names(b, "sequence", source), "frame": _frames(b, source),
                        "t": _numbers(b, "t", source), "object": _names(b, "object", source)})
    for col in ("x1", "y1", "x2", "y2"):
        out[col] = _numbers(b, col, source)
    for lo, hi in (("x1", "x2"), ("y1", "y2")):
        bad = out[hi].to_numpy() < out[lo].to_numpy()
        if bad.any():
            pos = int(np.flatnonzero(bad)[0])
            raise QSRKError(f"{source}: column {hi!r}, {_row(pos)}: expected {hi} >= {lo} = {out[lo].iloc[pos]:g}, "
                            f"got {out[hi].iloc[pos]:g}")
    dup = out.duplicated(["sequence", "frame", "object"]).to_numpy()
    if dup.any():
        pos = int(np.flatnonzero(dup)[0])
        r = out.iloc[pos]
        raise QSRKError(f"{source}: {_row(pos)}: duplicate box for (sequence, frame, object) = ({r['sequence']}, "
                        f"{r['frame']}, {r['object']}); expected one box per object and frame")
    first_t = out.groupby(["sequence", "frame"], sort=False)["t"].transform("first").to_numpy()
    differs = out["t"].to_numpy() != first_t
    if differs.any():
        pos = int(np.flatnonzero(differs)[0])
        r = out.iloc[pos]
        raise QSRKError(f"{source}: column 't', {_row(pos)}: expected one time per frame, got {r['t']:g} in sequence "
                        f"{r['sequence']!r}, frame {r['frame']}, which another box gives as {first_t[pos]:g}")
    frames = out.drop_duplicates(["sequence", "frame"]).sort_values(["sequence", "frame"], kind="stable")
    same = frames["sequence"].to_numpy()[1:] == frames["sequence"].to_numpy()[:-1]
    back = same & (np.diff(frames["t"].to_numpy()) <= 0)
    if back.any():
        i = int(np.flatnonzero(back)[0]) + 1
        pos, prev = int(frames.index[i]), frames.iloc[i - 1]
        r = frames.iloc[i]
        raise QSRKError(f"{source}: column 't', {_row(pos)}: expected t strictly increasing with the frame in "
                        f"sequence {r['sequence']!r}, got t = {r['t']:g} at frame {r['frame']} after t = "
                        f"{prev['t']:g} at frame {prev['frame']}")
    return out


# ---- depth frames ----------------------------------------------------------------------------------------
def depth_files(depth_dir: str | os.PathLike, sequences: Sequence[str]) -> dict[str, dict[int, Path]]:
    """sequence -> frame -> depth image. A folder <depth_dir>/<sequence>/ per sequence when they exist, else (one
    sequence only) <depth_dir> itself; a frame's file is the PNG/TIFF whose name is its number (000012.png or
    12.png for frame 12), uint16 depth / camera depth_scale = metres along the optical axis, 0 = no reading
    (the layout of a video folder's depth/, perception/video.py)."""
    root = Path(depth_dir)
    if not root.is_dir():
        raise QSRKError(f"--depth-dir: expected a folder of depth frames, got {str(root)!r} (not a folder)")
    out = {}
    for seq in sequences:
        folder = root / seq
        if not folder.is_dir():
            if len(sequences) > 1:
                raise QSRKError(f"{root}: expected a subfolder {seq!r} of depth frames per sequence (the boxes "
                                f"have {len(sequences)} sequences), found no {str(folder)!r}")
            folder = root
        index = {}
        for p in folder.iterdir():
            if p.suffix.lower() in DEPTH_SUFFIXES and p.stem.isdigit():
                index[int(p.stem)] = p
        out[seq] = index
    return out


def _read_depth(path: Path, camera: CameraModel) -> np.ndarray:
    import cv2

    from .video import read_image

    raw = read_image(path, cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2:
        raise QSRKError(f"{path}: depth: expected a single-channel image, got shape {list(raw.shape)}")
    return raw.astype(np.float64) / camera.depth_scale


# ---- the table ---------------------------------------------------------------------------------------------
def _pairs_of(objects: Sequence[str], pairs: PairSet | None) -> list[tuple[str, str]]:
    """The ordered pairs measured in a sequence with these objects (first-appearance order)."""
    if pairs is None:
        return [(a, b) for a in objects for b in objects if a != b]
    present = set(objects)
    return [p for p in pairs.pairs if p[0] in present or p[1] in present]


def _as_pair_set(pairs, source: str) -> PairSet | None:
    if pairs is None or isinstance(pairs, PairSet):
        return pairs
    return pair_set(list(pairs), source=source)


def box_tracks(boxes: pd.DataFrame, pairs: PairSet | Iterable[tuple[str, str]] | None = None,
               labels: pd.DataFrame | None = None, camera: CameraModel | None = None,
               depth_dir: str | os.PathLike | None = None, rates: RateOptions | None = None,
               signed_gap: bool = False, unknown_labels: str = "error", source: str = "boxes") -> pd.DataFrame:
    """Boxes (columns sequence, frame, t, object, x1, y1, x2, y2; pixels) -> the track table.

    Output: sequence, frame, t, subject, object, m1..m7 (module docstring), then the label columns; one row per
    ordered pair and frame of its sequence where either object has a box (a sequence's frames are those with
    any box), every metric NaN where a box is missing (the rates also at the next frame, or the next window).
    Rows: sequence (first appearance), pair, frame. Rates are taken over the sequence's frames, so a frame
    without either box breaks a rate as a missing value does.
    pairs: None (all ordered pairs of each sequence's objects), a PairSet (perception.pairs, e.g. load_pairs)
    or (subject, object) tuples; a pair is measured in each sequence where one of its objects has a box, and a
    pair's object that has no box anywhere is an error (a misspelt name would otherwise give an all-NaN track).
    labels: a table with sequence, frame, subject, object and label columns, joined onto the rows (unlabelled
    rows: ""); a label row matching no output row is an error (unknown_labels="error", the default: usually a
    frame numbering or a name that differs) or is dropped with a warning that counts them ("drop").
    camera and depth_dir (both or neither): metres, world frame (module docstring; `depth_files` for the
    folder layout). rates: RateOptions (default: consecutive-frame differences). signed_gap: m1 < 0 for
    overlapping boxes (minus the penetration depth).
    """
    rates = check_rate_options(rates or RateOptions())
    if unknown_labels not in UNKNOWN_LABELS:
        raise QSRKError(f"unknown_labels: expected one of {list(UNKNOWN_LABELS)}, got {unknown_labels!r}")
    if (camera is None) != (depth_dir is None):
        raise QSRKError("camera and depth folder: give both (metres) or neither (pixels), got only the "
                        f"{'camera' if camera is not None else 'depth folder'}")
    b = check_boxes(boxes, source)
    pairs = _as_pair_set(pairs, "pairs")
    if pairs is not None:
        known = set(b["object"])
        absent = [n for n in pairs.names if n not in known]
        if absent:
            raise QSRKError(f"pairs: object(s) {absent} have no box in {source}; the boxes' objects are "
                            f"{sorted(known)}")
    sequences = list(dict.fromkeys(b["sequence"]))
    depth = depth_files(depth_dir, sequences) if camera is not None else None
    tables = [_sequence_tracks(g, pairs, camera, None if depth is None else depth[s], rates, signed_gap)
              for s, g in b.groupby("sequence", sort=False)]
    tables = [t for t in tables if len(t)]
    if not tables:
        raise QSRKError(f"pairs: none of the pairs {list(pairs.pairs) if pairs else []} has a box in {source}")
    df = pd.concat(tables, ignore_index=True)
    if labels is not None:
        df = join_labels(df, labels, unknown_labels)
    return df


def _sequence_tracks(b: pd.DataFrame, pairs: PairSet | None, camera: CameraModel | None,
                     depth: dict[int, Path] | None, rates: RateOptions, signed_gap: bool) -> pd.DataFrame:
    """The rows of one sequence's boxes b (checked); see box_tracks."""
    seq = b["sequence"].iloc[0]
    frames = np.unique(b["frame"].to_numpy())
    times = b.drop_duplicates("frame").set_index("frame")["t"].reindex(frames).to_numpy(dtype=float)
    objects = list(dict.fromkeys(b["object"]))
    pos = np.searchsorted(frames, b["frame"].to_numpy())
    coords = b[["x1", "y1", "x2", "y2"]].to_numpy(dtype=float)
    box = {}
    for name, sel in b.groupby("object", sort=False).indices.items():
        box[name] = np.full((len(frames), 4), np.nan)
        box[name][pos[sel]] = coords[sel]
    centres = {n: box_centres(a) for n, a in box.items()}                     # pixels [T, 2]
    z = None
    if camera is not None:
        z = {n: np.full(len(frames), np.nan) for n in objects}
        for k, frame in enumerate(frames):
            path = depth.get(int(frame))
            if path is None:
                raise QSRKError(f"depth frames of sequence {seq!r}: expected a depth image for frame {frame} "
                                f"(e.g. {frame:06d}.png), found none")
            d = _read_depth(path, camera)
            for n in objects:
                if np.isfinite(box[n][k, 0]):
                    z[n][k] = box_depth(box[n][k], d)
        centres = {n: lift_centre(centres[n], z[n], camera) for n in objects}    # metres [T, 3]
    vel = None
    if rates.method == "savgol":
        vel = {n: savgol_velocity(times, centres[n], rates.window, rates.order) for n in objects}
    empty = np.full((len(frames), 4), np.nan)
    parts = []
    for s, o in _pairs_of(objects, pairs):
        a, c = box.get(s, empty), box.get(o, empty)
        present = np.isfinite(a[:, 0]) | np.isfinite(c[:, 0])
        nan_c = np.full((len(frames), centres[objects[0]].shape[1]), np.nan)
        v = None if vel is None else (vel.get(s, nan_c), vel.get(o, nan_c))
        m2_5 = pair_rates(times, centres.get(s, nan_c), centres.get(o, nan_c), rates, v)
        # centre_rates gives m4 (m5) a value when only the object's (subject's) previous centre is known; a row
        # with a box missing is a missing observation here, all of its metrics NaN
        m2_5[~(np.isfinite(a[:, 0]) & np.isfinite(c[:, 0]))] = np.nan
        gaps = rectangle_axis_gaps(a, c)
        if camera is not None:  # the pixel gap in metres at the pair's depth (module docstring)
            zbar = (z.get(s, np.full(len(frames), np.nan)) + z.get(o, np.full(len(frames), np.nan))) / 2
            gaps = gaps * zbar[:, None] / np.array([camera.fx, camera.fy])
        parts.append(pd.DataFrame({
            "sequence": seq, "frame": frames[present], "t": times[present], "subject": s, "object": o,
            "m1": gap_from_axis_gaps(gaps, signed_gap)[present],
            **{f"m{i + 2}": m2_5[present, i] for i in range(4)},
            "m6": box_coverage(a, c)[present], "m7": box_coverage(c, a)[present],
        }))
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def join_labels(tracks: pd.DataFrame, labels: pd.DataFrame, unknown_labels: str = "error",
                source: str = "labels") -> pd.DataFrame:
    """tracks with the label table's label columns joined on (sequence, frame, subject, object); "" where a row
    has no label. Errors: a missing key column, no label column, a label column that the tracks already have,
    a fractional frame, a duplicate key; a label row that matches no track row raises (unknown_labels="error")
    or is dropped with a warning that counts them ("drop")."""
    if unknown_labels not in UNKNOWN_LABELS:
        raise QSRKError(f"unknown_labels: expected one of {list(UNKNOWN_LABELS)}, got {unknown_labels!r}")
    for col in LABEL_KEYS:
        if col not in labels.columns:
            raise QSRKError(f"{source}: missing column {col!r} (expected {list(LABEL_KEYS)} and label columns; have "
                            f"{list(labels.columns)})")
    columns = [c for c in labels.columns if c not in LABEL_KEYS]
    if not columns:
        raise QSRKError(f"{source}: expected label columns besides {list(LABEL_KEYS)}, got none")
    clash = [c for c in columns if c in tracks.columns]
    if clash:
        raise QSRKError(f"{source}: label column(s) {clash} clash with the track table's columns; rename them")
    lab = labels.reset_index(drop=True)
    keys = pd.DataFrame({"sequence": _names(lab, "sequence", source), "frame": _frames(lab, source),
                         "subject": _names(lab, "subject", source), "object": _names(lab, "object", source)})
    dup = keys.duplicated().to_numpy()
    if dup.any():
        pos = int(np.flatnonzero(dup)[0])
        raise QSRKError(f"{source}: {_row(pos)}: duplicate label row for (sequence, frame, subject, object) = "
                        f"({', '.join(str(v) for v in keys.iloc[pos])})")
    values = pd.concat([keys, lab[columns].astype(object).where(lab[columns].notna(), "").astype(str)], axis=1)
    merged = tracks.merge(values, on=list(LABEL_KEYS), how="left", validate="one_to_one")
    matched = keys.merge(tracks[list(LABEL_KEYS)], on=list(LABEL_KEYS), how="left", indicator=True)
    unknown = (matched["_merge"] != "both").to_numpy()
    if unknown.any():
        pos = int(np.flatnonzero(unknown)[0])
        what = (f"{int(unknown.sum())} of {len(keys)} label rows match no track row, e.g. {_row(pos)}: "
                f"({', '.join(str(v) for v in keys.iloc[pos])})")
        if unknown_labels == "error":
            raise QSRKError(f"{source}: {what}; expected labels only for frames where the pair's subject or "
                            "object has a box (check the frame numbering and the names), or drop them "
                            "(--unknown-labels drop)")
        warnings.warn(f"{source}: {what}; dropped", stacklevel=2)
    for c in columns:
        merged[c] = merged[c].fillna("").astype(str)
    return merged
