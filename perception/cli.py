"""The `perceive` and `overlay` commands (registered into `qsrk`; docs/perception.md).

qsrk perceive VIDEO_DIR [VIDEO_DIR ...] --out tracks.parquet [--model MODEL.onnx | --masks] [--pairs FILE] ...
qsrk overlay VIDEO_DIR --out overlay.gif [--tracks TABLE [--qsr-model MODEL.npz]] [--show hand:bottle ...] ...
qsrk boxes BOXES.csv --out tracks.parquet [--pairs FILE] [--labels LABELS.csv] [--camera camera.json --depth-dir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from qsr_kinematics.errors import QSRKError


def _add_source_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help="ONNX segmenter (its card: the same name with .json); default: the shipped "
                                   "SimKitchen model")
    p.add_argument("--masks", action="store_true",
                   help="read instance masks from each video's masks/ folder instead of segmenting")
    p.add_argument("--pairs", help="JSON/YAML pairs file (objects and ordered pairs); default: the paper's Table I")
    p.add_argument("--providers", default=None, help="onnxruntime providers: 'auto' (GPU when present) or a "
                                                      "comma-separated list; default CPU")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")


def _add_rate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rate-method", default="difference", choices=["difference", "savgol"],
                   help="m3..m5: backward differences (default) or a causal Savitzky-Golay derivative")
    p.add_argument("--rate-window", type=int, default=1, help="frames of the rate window (default 1, the paper's)")
    p.add_argument("--savgol-order", type=int, default=2, help="Savitzky-Golay polynomial degree (default 2)")


def register(subparsers) -> None:
    """Add the `perceive`, `overlay` and `boxes` subparsers."""
    p = subparsers.add_parser("perceive", help="RGB-D video folders -> metric-track table (segment, track, "
                                               "point clouds, m1..m5)",
                              description="Segment (or read masks), track, back-project and measure m1..m5 for "
                                          "every pair; writes the metric-track table (docs/perception.md).")
    p.add_argument("videos", nargs="+", help="video folders (rgb/, depth/, camera.json; or camera subfolders)")
    p.add_argument("--out", required=True, help="track table to write (.parquet or .csv)")
    _add_source_args(p)
    _add_rate_args(p)
    p.add_argument("--outliers", default="grid", choices=["grid", "knn", "none"],
                   help="statistical outlier removal (default grid: image neighbours)")
    p.add_argument("--erode", type=int, default=1, help="mask erosion in pixels (default 1)")
    p.add_argument("--voxel", type=float, default=None, help="voxel size in metres (default: no downsampling)")
    p.add_argument("--min-points", type=int, default=5, help="fewer points = object unseen (default 5)")
    p.add_argument("--carry-occluded", action="store_true",
                   help="object permanence: measure a vanished object at its last cloud while nothing that moves "
                        "touches it (default off: its pairs' metrics are NaN)")
    p.add_argument("--carry-speed", type=float, default=None,
                   help="with --carry-occluded: centre speed in m/s above which an object is moving (default 0.1)")
    p.add_argument("--carry-contact", type=float, default=None,
                   help="with --carry-occluded: min point distance in metres at or below which clouds touch "
                        "(default 0.08)")
    p.add_argument("--carry-agents", default=None,
                   help="with --carry-occluded: comma-separated classes that move on their own and are never "
                        "carried (default hand,human; '' for none)")
    p.add_argument("--carry-fixtures", default=None,
                   help="with --carry-occluded: comma-separated classes that stay in place and never count as "
                        "moving, e.g. a refrigerator whose door opens (default refrigerator,dining_table; '' for "
                        "none)")
    p.add_argument("--carry-attached", default=None,
                   help="with --carry-occluded: comma-separated part:body class pairs, e.g. hand:human; an unseen "
                        "part is measured at its last cloud moved with its body's centre while the body is seen "
                        "(default none)")
    p.add_argument("--carry-backward", action="store_true",
                   help="with --carry-occluded, offline: also measure an object at its next seen cloud over the "
                        "frames before it (an item in a closed refrigerator from the first frame), by the same "
                        "rule run backwards in time; the table then depends on later frames")
    p.add_argument("--jobs", type=int, default=None,
                   help="videos perceived at once, each in its own process (default 1; with --scheduler local: "
                        "the cluster's workers, default the CPU count); docs/distributed.md")
    p.add_argument("--scheduler", default=None,
                   help="run the videos on Dask distributed: a scheduler address (tcp://host:8786) or 'local' "
                        "(a LocalCluster on this machine); needs qsr-kinematics[dask]")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_perceive)

    o = subparsers.add_parser("overlay", help="annotated GIF/video: masks, names and relations of chosen pairs",
                              description="Write an annotated GIF or video of one video folder: tracked masks, "
                                          "object names and the RCC/QTC/QDC relations of chosen pairs.")
    o.add_argument("video", help="video folder")
    o.add_argument("--out", required=True, help="output .gif, .mp4 or .avi")
    _add_source_args(o)
    o.add_argument("--tracks", help="relations from this table: a prediction (qsrk filter/smooth/viterbi), a "
                                    "labelled table, or a metric table (then --qsr-model or the thresholds); "
                                    "default: the video's own tracks.parquet labels when present")
    o.add_argument("--qsr-model", help="with --tracks: filter the metrics with this fitted model (.npz)")
    o.add_argument("--show", nargs="+", default=None,
                   help="pairs to list, as subject:object (default: hand:bottle hand:refrigerator "
                        "refrigerator:bottle when they are among the pairs, else the first three pairs)")
    o.add_argument("--fps", type=float, default=None, help="frames per second of the output (default: the "
                                                            "video's, divided by --every)")
    o.add_argument("--every", type=int, default=1, help="keep every N-th frame (default 1)")
    o.add_argument("--max-frames", type=int, default=None, help="stop after this many output frames")
    o.add_argument("--no-progress", action="store_true", help="no progress bar")
    o.set_defaults(func=run_overlay)

    b = subparsers.add_parser("boxes", help="per-frame 2-D boxes -> metric-track table (m1..m7, pixels or metres)",
                              description="Turn per-frame 2-D boxes (sequence, frame, t, object, x1, y1, x2, y2) "
                                          "into the metric-track table: gap, centre distance, its rates and the "
                                          "boxes' coverage per ordered pair (docs/tracks.md).")
    b.add_argument("boxes", help="boxes table (.csv or .parquet): sequence, frame, t, object, x1, y1, x2, y2")
    b.add_argument("--out", required=True, help="track table to write (.parquet or .csv)")
    b.add_argument("--pairs", help="JSON/YAML pairs file (perception/pairs.py); default: all ordered pairs of "
                                   "each sequence's objects")
    b.add_argument("--labels", help="label table: sequence, frame, subject, object and label columns")
    b.add_argument("--unknown-labels", default="error", choices=["error", "drop"],
                   help="label rows that match no track row: refuse (default) or drop them with a warning")
    b.add_argument("--camera", help="camera.json (with --depth-dir): metres from the depth inside each box")
    b.add_argument("--depth-dir", help="depth frames, one subfolder per sequence (or the frames themselves for "
                                       "one sequence), named by frame number")
    b.add_argument("--signed-gap", action="store_true",
                   help="m1 < 0 for overlapping boxes: minus the penetration depth (default: 0 when they overlap)")
    _add_rate_args(b)
    b.set_defaults(func=run_boxes)


def _segmenter(args, workers: int = 1):
    """The segmenter of --model / --masks; with `workers` processes on this machine, each gets CPU count /
    workers onnxruntime threads unless --threads says otherwise (so the processes do not oversubscribe)."""
    if args.masks:
        if args.model:
            raise QSRKError("--model and --masks: give one (segment with a model, or read masks/ folders)")
        return None
    from .segmenter import Segmenter, default_model_path

    providers = args.providers
    if providers and providers != "auto":
        providers = [s.strip() for s in providers.split(",") if s.strip()]
    threads = args.threads
    if threads is None and workers > 1:
        threads = max(1, (os.cpu_count() or 1) // workers)
    return Segmenter(args.model or default_model_path(), providers=providers, threads=threads)


def _pairs(args, segmenter, videos):
    """The pairs, checked against what can be detected: the segmenter's classes, or with --masks the instance
    names of the videos' objects.json files (when they have them)."""
    from .pairs import PAPER_PAIRS, load_pairs, pair_set
    from .perceive import camera_views

    if segmenter is not None:
        classes = segmenter.card.object_classes
    else:
        names = {n for v in videos for view in camera_views(v) for n in view.instance_names.values()}
        classes = sorted(names) or None
    if args.pairs:
        return load_pairs(args.pairs, classes=classes)
    return pair_set(PAPER_PAIRS, classes=classes, source="the default pairs (the paper's Table I)")


def _jobs(args) -> tuple[int, int]:
    """(jobs for map_videos, processes on this machine that share its CPUs) from --jobs and --scheduler;
    refuses bad combinations, and --scheduler without Dask, before any work."""
    from .parallel import check_parallel

    local = args.scheduler == "local"
    jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1) if local else 1
    check_parallel(jobs, args.scheduler, names=("--jobs", "--scheduler"))
    return jobs, jobs if (local or args.scheduler is None) else 1


def run_perceive(args) -> int:
    from qsr_kinematics.outputs import Output, check_outputs
    from qsr_kinematics.tracks import write_tracks

    check_outputs([Output("--out", args.out, "table")], {"--model": args.model, "--pairs": args.pairs},
                  videos=args.videos)

    from .clouds import CloudOptions
    from .metrics import RateOptions
    from .occlusion import CarryOptions, check_carry_options
    from .perceive import PerceptionOptions, perceive

    carry = None
    if args.carry_occluded:
        def classes(text):
            return None if text is None else tuple(a.strip() for a in text.split(",") if a.strip())

        def attached(text):
            if text is None:
                return None
            pairs = [a.strip() for a in text.split(",") if a.strip()]
            bad = [a for a in pairs if a.count(":") != 1]
            if bad:
                raise QSRKError(f"--carry-attached: expected part:body class pairs separated by commas, got {bad[0]!r}")
            return tuple(tuple(x.strip() for x in a.split(":")) for a in pairs)

        given = {k: v for k, v in (("moving_speed", args.carry_speed), ("contact_distance", args.carry_contact),
                                   ("agents", classes(args.carry_agents)),
                                   ("fixtures", classes(args.carry_fixtures)),
                                   ("attached", attached(args.carry_attached))) if v is not None}
        given["backward"] = bool(args.carry_backward)
        carry = check_carry_options(CarryOptions()._replace(**given))
    elif any(v is not None for v in (args.carry_speed, args.carry_contact, args.carry_agents,
                                     args.carry_fixtures, args.carry_attached)) or args.carry_backward:
        raise QSRKError("--carry-speed / --carry-contact / --carry-agents / --carry-fixtures / --carry-attached / "
                        "--carry-backward: they tune --carry-occluded, which is not given")
    jobs, workers = _jobs(args)
    segmenter = _segmenter(args, workers)
    pairs = _pairs(args, segmenter, args.videos)
    options = PerceptionOptions(
        clouds=CloudOptions(erode_px=args.erode, outliers=args.outliers, voxel=args.voxel),
        rates=RateOptions(args.rate_method, args.rate_window, args.savgol_order), min_points=args.min_points,
        carry=carry)
    t0 = time.perf_counter()
    df = perceive(args.videos, pairs, segmenter, options, progress=not args.no_progress, jobs=jobs,
                  scheduler=args.scheduler)
    seconds = time.perf_counter() - t0
    write_tracks(df, args.out)
    frames = int(df.groupby("sequence")["frame"].nunique().sum())
    print(json.dumps({"out": str(args.out), "videos": len(args.videos), "frames": frames, "rows": len(df),
                      "pairs": len(pairs.pairs), "seconds": round(seconds, 2), "jobs": jobs,
                      "scheduler": args.scheduler,
                      "frames_per_second": round(frames / seconds, 2) if seconds > 0 else None,
                      "m1_missing_share": round(float(df["m1"].isna().mean()), 4),
                      "unseen_share": round(float(((df["since_seen_subject"] != 0)
                                                   | (df["since_seen_object"] != 0)).mean()), 4),
                      "segmenter": str(segmenter.model_path) if segmenter is not None else "masks/ folders"}))
    return 0


def run_boxes(args) -> int:
    from qsr_kinematics.outputs import Output, check_outputs
    from qsr_kinematics.tracks import write_tracks

    check_outputs([Output("--out", args.out, "table")], {"BOXES": args.boxes, "--pairs": args.pairs,
                                                         "--labels": args.labels, "--camera": args.camera},
                  videos=[args.depth_dir] if args.depth_dir else ())
    if (args.camera is None) != (args.depth_dir is None):
        raise QSRKError("--camera and --depth-dir: give both (metres) or neither (pixels)")

    from .boxes import box_tracks, read_box_labels, read_boxes
    from .metrics import RateOptions
    from .pairs import load_pairs

    camera = None
    if args.camera:
        from .camera import camera_from_dict

        path = Path(args.camera)
        try:
            camera = camera_from_dict(json.loads(path.read_text()), source=str(path))
        except FileNotFoundError:
            raise QSRKError(f"--camera: {path}: no such file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise QSRKError(f"--camera: {path}: cannot read JSON: {err}") from None
    t0 = time.perf_counter()
    df = box_tracks(read_boxes(args.boxes), load_pairs(args.pairs) if args.pairs else None,
                    read_box_labels(args.labels) if args.labels else None, camera, args.depth_dir,
                    RateOptions(args.rate_method, args.rate_window, args.savgol_order), args.signed_gap,
                    args.unknown_labels, source=str(args.boxes))
    write_tracks(df, args.out)
    print(json.dumps({"out": str(args.out), "sequences": int(df["sequence"].nunique()), "rows": len(df),
                      "pairs": int(df.groupby(["subject", "object"]).ngroups),
                      "units": "metres" if camera is not None else "pixels",
                      "m1_missing_share": round(float(df["m1"].isna().mean()), 4),
                      "seconds": round(time.perf_counter() - t0, 2)}))
    return 0


def _parse_show(items: list[str]) -> list[tuple[str, str]]:
    out = []
    for item in items:
        parts = item.split(":")
        if len(parts) != 2 or not all(parts):
            raise QSRKError(f"--show: expected subject:object, got {item!r}")
        out.append((parts[0], parts[1]))
    return out


def _relations(args, video: Path):
    from qsr_kinematics.tracks import read_tracks, read_tracks_loose

    if args.tracks is None:
        if args.qsr_model:
            raise QSRKError("--qsr-model needs --tracks (the metric table to filter)")
        own = video / "tracks.parquet"
        return read_tracks(own) if own.is_file() else None
    table = read_tracks_loose(args.tracks)
    if "frame" not in table.columns:
        raise QSRKError(f"{args.tracks}: expected a 'frame' column (tables written by qsrk perceive have one)")
    if args.qsr_model:
        from qsr_kinematics.model_io import load_model
        from qsr_kinematics.pipeline import predict

        pred = predict(load_model(args.qsr_model), table, "filter", source=str(args.tracks))
    elif not any(c in table.columns for c in ("rcc", "qtc", "qdc")):
        from qsr_kinematics.pipeline import thresholds_predict

        pred = thresholds_predict(table)
    else:
        return table
    pred["frame"] = table["frame"].to_numpy()
    return pred


def run_overlay(args) -> int:
    from qsr_kinematics.outputs import Output, check_outputs

    from .overlay import overlay_frames, write_animation
    from .perceive import camera_views

    check_outputs([Output("--out", args.out, "animation")], {"--tracks": args.tracks, "--qsr-model": args.qsr_model,
                                                             "--model": args.model, "--pairs": args.pairs},
                  videos=[args.video])

    if args.every < 1:
        raise QSRKError(f"--every: expected an integer >= 1, got {args.every}")
    video = Path(args.video)
    segmenter = _segmenter(args)
    pairs = _pairs(args, segmenter, [video])
    if args.show is None:
        preferred = [("hand", "bottle"), ("hand", "refrigerator"), ("refrigerator", "bottle")]
        show = [p for p in preferred if p in pairs.pairs] or list(pairs.pairs[:3])
    else:
        show = _parse_show(args.show)
    relations = _relations(args, video)
    times = camera_views(video)[0].times
    fps = args.fps or (1.0 / float(times[1] - times[0]) / args.every if len(times) > 1 else 1.0)
    frames = overlay_frames(video, pairs, show, relations, segmenter, args.every, args.max_frames,
                            progress=not args.no_progress)
    n = write_animation(frames, args.out, fps)
    print(json.dumps({"out": str(args.out), "frames": n, "fps": round(fps, 3)}))
    return 0
