"""The calculi observation models against the paper's one-Gaussian DBN and the thresholds, on SimKitchen.

Exact metrics (the demo's part 2): metrics from the geometry, both presets fitted by counting on 2/3 of the
set-A videos, filtered online on the held-out set-A videos and on set B (new object shapes).
Perceived metrics (--perceived, the demo's part 3): 640 x 480 renders through the shipped ONNX segmenter and
the point-cloud pipeline; both presets fitted on the perceived training videos (set A, seed 3), filtered on
the perceived held-out videos (set A, seed 0), scored against the exact labels on all steps and split into
steps where both objects are seen and steps where one is not (since_seen columns; "hand u.": the hand's pairs
while the hand is unseen); both presets also with
the visibility variable (qsrnet(visibility=True), the preset qsrnet-calculi-visibility, and that preset with
one-scale threshold noise; the visibility column from the since_seen columns, perception.visibility).

    python -m experiments.calculi_eval [--videos 12] [--seed 0] [--out out/calculi_eval]
    python -m experiments.calculi_eval --perceived [--perceived-videos 4] [--carry none|forward|both|attached]
        [--mode filter|smooth|viterbi] [--out out/calculi_eval]
--carry perceives both parts with occlusion carrying (CarryOptions(), forward; CarryOptions(backward=True), both
ways, offline; attached: both ways and the hand carried with the human, CarryOptions(attached=(("hand",
"human"),))); the steps scored as unseen are still those where an object is not seen. --mode: how the held-out steps
are labelled (filter: online, as the paper; smooth or viterbi: offline), the same for every estimator. The perceived rows end
with the one-Gaussian and the visibility preset fitted once per subject class (one model for the human's pairs,
one for the hand's, ...; each pair filtered by its subject's model).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import pandas as pd

from qsr_kinematics.learning import fit
from qsr_kinematics.model_set import fit_by
from qsr_kinematics.pipeline import evaluate, predict, thresholds_predict
from qsr_kinematics.spec import load_spec, qsrnet


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="experiments.calculi_eval", description=__doc__.splitlines()[0])
    ap.add_argument("--videos", type=int, default=12, help="SimKitchen videos per object set (default 12)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/calculi_eval")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--perceived", action="store_true", help="perceived metrics instead of exact ones")
    ap.add_argument("--perceived-videos", type=int, default=4, help="--perceived: training and held-out videos each")
    ap.add_argument("--carry", choices=["none", "forward", "both", "attached"], default="none",
                    help="--perceived: occlusion carrying (perception.occlusion): none (default), forward (causal), "
                         "both ways (offline), or both ways with the hand attached to the human")
    ap.add_argument("--mode", choices=["filter", "smooth", "viterbi"], default="filter",
                    help="how the models label the held-out steps: filter (online, default), smooth (offline "
                         "marginals) or viterbi (offline, the most likely joint path)")
    args = ap.parse_args(argv)
    if args.perceived:
        return _perceived(args)
    from experiments.simkitchen import generate_dataset

    t0 = time.perf_counter()
    tables = {}
    for object_set in ("A", "B"):
        cached = Path(args.out) / f"simkitchen_{object_set}" / "tracks.parquet"
        if cached.exists() and len(pd.read_parquet(cached)["sequence"].unique()) == args.videos:
            tables[object_set] = pd.read_parquet(cached)  # the same videos: generation is deterministic per seed
            continue
        summary = generate_dataset(Path(args.out) / f"simkitchen_{object_set}", videos=args.videos, seed=args.seed,
                                   object_set=object_set, width=160, height=120, progress=not args.no_progress)
        tables[object_set] = pd.read_parquet(summary["tracks"])
    names = sorted(tables["A"]["sequence"].unique())
    n_train = max(1, (2 * len(names)) // 3)
    train = tables["A"][tables["A"]["sequence"].isin(names[:n_train])]
    tests = {f"held-out set A ({len(names) - n_train} videos)": tables["A"][tables["A"]["sequence"].isin(
        names[n_train:])], f"set B ({args.videos} videos)": tables["B"]}
    models = {"qsrnet (one Gaussian)": fit(qsrnet(), train),
              "qsrnet-calculi": fit(qsrnet(observations="calculi"), train)}
    for label, test in tests.items():
        print(f"\nSimKitchen exact metrics, {label}\n{'estimator':<24} {'RCC':>8} {'QTC':>8} {'QDC':>8}")
        rows = {name: evaluate(predict(m, test, args.mode), test) for name, m in models.items()}
        rows["thresholds baseline"] = evaluate(thresholds_predict(test), test)
        for name, acc in rows.items():
            print(f"{name:<24} {acc['rcc']:7.2f}% {acc['qtc']:7.2f}% {acc['qdc']:7.2f}%")
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    return 0


def _perceived(args) -> int:
    from experiments.estimators.observation_models import calculi_visibility_spec
    from experiments.occlusion_eval import ensure_videos, unseen_rows
    from perception import CarryOptions, PerceptionOptions, load_default, pair_set, perceive, visibility

    t0 = time.perf_counter()
    segmenter = load_default()
    carry = {"none": None, "forward": CarryOptions(), "both": CarryOptions(backward=True),
             "attached": CarryOptions(backward=True, attached=(("hand", "human"),))}[args.carry]
    suffix = "" if carry is None else f"_carry_{args.carry}"
    tables = {}
    for part, seed in (("train", 3), ("test", 0)):
        cached = Path(args.out) / f"perceived_{part}{suffix}.parquet"
        if cached.exists():
            tables[part] = pd.read_parquet(cached)
            continue
        folders = ensure_videos(Path(args.out) / f"perceived_{part}", seed, args.perceived_videos,
                                progress=not args.no_progress)
        tables[part] = perceive(folders, pair_set(), segmenter, PerceptionOptions(carry=carry),
                                progress=not args.no_progress)
        tables[part].to_parquet(cached, index=False)
    for table in tables.values():  # the observed column of the visibility presets
        table["visibility"] = visibility(table["since_seen_subject"], table["since_seen_object"])
    train, test = tables["train"], tables["test"]
    models = {"qsrnet (one Gaussian)": fit(qsrnet(), train),
              "qsrnet-calculi": fit(qsrnet(observations="calculi"), train),
              "qsrnet + visibility": fit(qsrnet(visibility=True), train),
              "qsrnet-calculi-visibility": fit(load_spec("qsrnet-calculi-visibility"), train),
              "  the same, one-scale noise": fit(calculi_visibility_spec(), train)}
    unseen = unseen_rows(test)
    hand_unseen = (test["subject"] == "hand") & (test["since_seen_subject"] != 0)  # the hand's pairs, hand unseen
    print(f"\nSimKitchen perceived metrics (carrying: {args.carry}), {test['sequence'].nunique()} held-out set-A videos "
          f"({100 * unseen.mean():.1f} % of pair-steps with an object unseen)")
    print(f"{'estimator':<26} {'steps':<7} {'RCC':>8} {'QTC':>8} {'QDC':>8}")
    preds = {name: predict(m, test, args.mode) for name, m in models.items()}
    for name, spec in (("qsrnet, per subject", qsrnet()),
                       ("calculi-visibility, per s.", load_spec("qsrnet-calculi-visibility"))):
        per_subject = fit_by(spec, train, "subject", source=f"{name} training videos")
        preds[name] = predict(per_subject, test, args.mode, source=f"{name} test videos")
    preds["thresholds baseline"] = thresholds_predict(test)
    for name, pred in preds.items():
        for label, rows in (("all", slice(None)), ("seen", ~unseen), ("unseen", unseen), ("hand u.", hand_unseen)):
            acc = evaluate(pred[rows], test[rows], columns=["rcc", "qtc", "qdc"])
            print(f"{name:<26} {label:<7} {acc['rcc']:7.2f}% {acc['qtc']:7.2f}% {acc['qdc']:7.2f}%")
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
