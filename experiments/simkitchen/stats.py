"""Label statistics of a generated data set: `python -m experiments.simkitchen.stats DIR [--json]`.

Shares are over all pairs and steps: RCC and QDC over every row, QTC over the labelled rows (its first step
per track is unlabelled); QTC also per tuple position. Occlusion: the share of (object, frame) where the object's
centroid projects into the image but no pixel of it is visible (mask). Generation time from dataset.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd

from qsr_kinematics.calculi import QDC_LABELS, QTC_SYMBOLS, RCC5
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.tracks import read_tracks

from .groundtruth import TRACKED


def label_shares(tracks: pd.DataFrame) -> dict:
    """{"rcc": {label: share}, "qtc": {...}, "qtc_position": [{symbol: share}] * 3, "qdc": {...}, counts}."""
    out: dict = {"rows": len(tracks), "videos": int(tracks["sequence"].nunique())}
    for col, labels in (("rcc", RCC5), ("qdc", QDC_LABELS)):
        vc = tracks[col].value_counts()
        out[col] = {lab: float(vc.get(lab, 0)) / len(tracks) for lab in labels}
    q = tracks.loc[tracks["qtc"] != "", "qtc"]
    out["qtc_unlabelled_rows"] = int((tracks["qtc"] == "").sum())
    vc = q.value_counts()
    out["qtc"] = {lab: float(n) / len(q) for lab, n in vc.items()}
    parts = q.str.split(",", expand=True)
    out["qtc_position"] = [{s: float((parts[i] == s).mean()) for s in QTC_SYMBOLS} for i in range(3)]
    return out


def occlusion(root: Path) -> dict:
    """Share of in-view (object, frame) with zero visible pixels, per tracked object and overall."""
    frames = []
    for p in sorted(root.glob("*/poses.parquet")):
        frames.append(pd.read_parquet(p, columns=["name", "pixels", "in_view"]))
    if not frames:
        raise QSRKError(f"{root}: expected <video>/poses.parquet files, found none")
    df = pd.concat(frames, ignore_index=True)
    df = df[df["name"].isin(TRACKED) & df["in_view"]]
    hidden = df["pixels"] == 0
    per = hidden.groupby(df["name"]).mean().reindex(list(TRACKED)).fillna(0.0)
    return {"overall": float(hidden.mean()), "per_object": {k: float(v) for k, v in per.items()},
            "steps": int(len(df))}


def dataset_stats(root) -> dict:
    root = Path(root)
    tracks = read_tracks(root / "tracks.parquet")
    out = {"labels": label_shares(tracks), "occlusion": occlusion(root)}
    meta = root / "dataset.json"
    if meta.exists():
        out["generation"] = json.loads(meta.read_text())
        out["generation"].pop("names", None)
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.2f} %"


def to_markdown(st: dict) -> str:
    lab = st["labels"]
    lines = [f"{lab['videos']} videos, {lab['rows']} rows (pair x step); "
             f"QTC unlabelled (first step of each track): {lab['qtc_unlabelled_rows']} rows", ""]
    for col in ("rcc", "qdc"):
        lines += [f"| {col.upper()} | share |", "|---|---|"]
        lines += [f"| {k} | {_pct(v)} |" for k, v in lab[col].items()]
        lines.append("")
    lines += ["| QTC position | - | 0 | + |", "|---|---|---|---|"]
    for i, pos in enumerate(lab["qtc_position"]):
        lines.append(f"| q{i + 1} | {_pct(pos['-'])} | {_pct(pos['0'])} | {_pct(pos['+'])} |")
    lines += ["", "| QTC tuple | share |", "|---|---|"]
    lines += [f"| {k} | {_pct(v)} |" for k, v in lab["qtc"].items()]
    occ = st["occlusion"]
    lines += ["", f"Fully occluded (in view, 0 visible pixels): {_pct(occ['overall'])} of {occ['steps']} "
              "object-steps", "", "| object | fully occluded |", "|---|---|"]
    lines += [f"| {k} | {_pct(v)} |" for k, v in occ["per_object"].items()]
    gen = st.get("generation")
    if gen:
        lines += ["", f"Generated in {gen['seconds']} s ({gen['videos']} videos, {gen['frames']} frames, "
                      f"{gen['width']}x{gen['height']}, {gen['fps']} Hz, {gen['workers']} workers)"]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.simkitchen.stats", description=__doc__.splitlines()[0])
    ap.add_argument("dir", help="a data set folder written by generate_dataset")
    ap.add_argument("--json", action="store_true", help="print JSON instead of Markdown tables")
    args = ap.parse_args(argv)
    try:
        st = dataset_stats(args.dir)
    except QSRKError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(st, indent=1) if args.json else to_markdown(st))
    return 0


if __name__ == "__main__":
    sys.exit(main())
