"""The main job end to end on generated data: sample labelled sequences from the qsrnet preset, fit the
kinematic DBN and the independent-HMM comparison model, filter held-out sequences, print accuracies.

    python -m qsr_kinematics.demo [--train 200] [--test 100] [--steps 120] [--seed 0] [--out out/demo]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .model_io import Model, save_model
from .pipeline import evaluate, fit, predict, sample_tracks, thresholds_predict
from .sampling import random_params
from .spec import independent_hmms, qsrnet
from .tracks import write_tracks


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="qsr_kinematics.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=200, help="training sequences (default 200)")
    ap.add_argument("--test", type=int, default=100, help="held-out sequences (default 100)")
    ap.add_argument("--steps", type=int, default=120, help="steps per sequence (default 120 = 30 s at 4 Hz)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/demo", help="folder for the tables and fitted models")
    args = ap.parse_args(argv)
    out = Path(args.out)
    t0 = time.perf_counter()

    def say(msg):
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", flush=True)

    truth = Model(qsrnet(), random_params(qsrnet(), seed=args.seed), {"method": "random_params"})
    train = sample_tracks(truth, args.train, args.steps, seed=args.seed + 1)
    test = sample_tracks(truth, args.test, args.steps, seed=args.seed + 2)
    write_tracks(train, out / "train.csv")
    write_tracks(test, out / "test.csv")
    say(f"sampled {args.train} training and {args.test} held-out sequences of {args.steps} steps "
        f"from a random qsrnet model -> {out}/train.csv, test.csv")
    models = {"qsrnet (fitted DBN)": fit(qsrnet(), train), "independent HMMs (fitted)": fit(independent_hmms(), train)}
    for m in models.values():
        save_model(m, out / f"{m.spec.name}.npz")
    say(f"fitted qsrnet and independent HMMs by counting -> {out}/qsrnet.npz, independent.npz")
    rows = {"true model": evaluate(predict(truth, test, "filter"), test)}
    for name, m in models.items():
        rows[name] = evaluate(predict(m, test, "filter"), test)
    rows["thresholds baseline"] = evaluate(thresholds_predict(test), test)
    say("filtered the held-out sequences online (p(z_t | m_1:t), MAP of each marginal)")
    print()
    print(f"{'estimator':<28} {'RCC':>8} {'QTC':>8} {'QDC':>8}")
    for name, acc in rows.items():
        print(f"{name:<28} {acc['rcc']:7.2f}% {acc['qtc']:7.2f}% {acc['qdc']:7.2f}%")
    print()
    say("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
