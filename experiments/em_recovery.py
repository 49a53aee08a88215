"""EM recovers a sampled model; semi-supervised EM with 10% labels against full supervision.

    OPENBLAS_NUM_THREADS=1 python experiments/em_recovery.py [--sequences 500] [--steps 120] [--smoke]

1. Draw a qsrnet model with random_params (seed 0), sample train and held-out sets.
2. Unsupervised MAP-EM from the deterministic-thresholds init; per-variable Viterbi accuracy on held-out data
   of the true model and of the fitted one (labels up to no permutation: the thresholds init anchors them),
   and the mean / max total variation distance between fitted and true CPT rows (rows weighted by how often
   the true model visits their parent configuration).
3. Semi-supervised: labels kept on 10% of the steps (chosen at random), EM; against fit_supervised on all
   labels of the same training data.
Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from qsr_kinematics.inference import engine_for  # noqa: E402
from qsr_kinematics.learning.em import (  # noqa: E402
    Chunk,  # noqa: E402
    EMOptions,
    array_source,
    fit_em,
    prepare_source,
)
from qsr_kinematics.learning.fit import initial_params  # noqa: E402
from qsr_kinematics.learning.supervised import fit_supervised  # noqa: E402
from qsr_kinematics.sampling import random_params, sample  # noqa: E402
from qsr_kinematics.spec import qsrnet  # noqa: E402


def viterbi_accuracy(spec, params, metrics, labels):
    eng = engine_for(spec)
    path = np.asarray(eng.unravel(eng.viterbi(params, metrics).states))
    return {v.name: float(100.0 * np.mean(path[..., i] == labels[..., i])) for i, v in enumerate(spec.variables)}


def cpt_tv(spec, fitted, truth, labels):
    """Per variable: (weighted mean, max over visited rows) of the total variation distance of CPT rows."""
    out = {}
    for v, var in enumerate(spec.variables):
        parents = [spec.index(p) for p in var.parents]
        f = np.asarray(fitted.transitions[v], float).reshape(-1, len(var.labels))
        t = np.asarray(truth.transitions[v], float).reshape(-1, len(var.labels))
        shape = [len(spec.variables[u].labels) for u in parents]
        prev = labels[:, :-1].reshape(-1, labels.shape[-1])
        rows = np.ravel_multi_index(tuple(prev[:, u] for u in parents), shape)
        w = np.bincount(rows, minlength=f.shape[0]).astype(float)
        tv = 0.5 * np.abs(f - t).sum(-1)
        visited = w >= 20
        out[var.name] = {"tv_mean": float(np.sum(w * tv) / w.sum()), "tv_max_rows_visited_20": float(tv.max(where=visited, initial=0.0))}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--sequences", type=int, default=500)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--max-iters", type=int, default=60)
    ap.add_argument("--label-fraction", type=float, default=0.1)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes (for the test suite)")
    args = ap.parse_args(argv)
    if args.smoke:
        args.sequences, args.steps, args.max_iters = 12, 20, 3
    spec = qsrnet()
    truth = random_params(spec, 0)
    labels, metrics, _ = sample(spec, truth, args.sequences, args.steps, seed=1)
    test_labels, test_metrics, _ = sample(spec, truth, max(args.sequences // 5, 4), args.steps, seed=2)
    lengths = np.full(args.sequences, args.steps, np.int32)
    res = {"sequences": args.sequences, "steps": args.steps}
    res["true_model_accuracy"] = viterbi_accuracy(spec, truth, test_metrics, test_labels)

    # 1. unsupervised EM from the thresholds init
    src = array_source(metrics, lengths)
    prep = prepare_source(spec, src)
    start = initial_params(spec, Chunk(metrics, lengths, None), "thresholds")
    t0 = time.perf_counter()
    em, hist = fit_em(spec, src, start, EMOptions(max_iters=args.max_iters, progress=False), prep)
    res["em_seconds"] = time.perf_counter() - t0
    res["em_iterations"] = hist["iterations"]
    res["em_log_posterior_monotone"] = bool(np.all(np.diff(hist["log_posterior"]) >= -1e-6 * abs(
        hist["log_posterior"][0])))
    # float32 E-steps: near convergence the log-posterior (~1e5) moves by its rounding noise
    res["em_log_posterior_largest_drop"] = float(max(0.0, -np.min(np.diff(hist["log_posterior"]))))
    res["em_log_posterior_total_gain"] = float(hist["log_posterior"][-1] - hist["log_posterior"][0])
    res["em_accuracy"] = viterbi_accuracy(spec, em, test_metrics, test_labels)
    res["em_cpt_tv"] = cpt_tv(spec, em, truth, labels)
    res["em_accuracy_gap_points"] = {k: res["true_model_accuracy"][k] - res["em_accuracy"][k]
                                     for k in res["em_accuracy"]}

    # 2. semi-supervised EM (labels on a fraction of the steps) against full supervision
    rng = np.random.default_rng(3)
    keep = rng.random(labels.shape[:2]) < args.label_fraction
    partial = np.where(keep[..., None], labels, -1).astype(np.int32)
    sup, _ = fit_supervised(spec, labels, metrics, lengths)
    res["supervised_accuracy"] = viterbi_accuracy(spec, sup, test_metrics, test_labels)
    src_semi = array_source(metrics, lengths, partial)
    start = initial_params(spec, Chunk(metrics, lengths, partial), "thresholds")
    t0 = time.perf_counter()
    semi, hist = fit_em(spec, src_semi, start, EMOptions(max_iters=args.max_iters, progress=False), prep)
    res["semi_seconds"] = time.perf_counter() - t0
    res["semi_iterations"] = hist["iterations"]
    res["semi_accuracy"] = viterbi_accuracy(spec, semi, test_metrics, test_labels)
    res["semi_gap_vs_supervised_points"] = {k: res["supervised_accuracy"][k] - res["semi_accuracy"][k]
                                            for k in res["semi_accuracy"]}
    for key in ("true_model_accuracy", "em_accuracy", "supervised_accuracy", "semi_accuracy"):
        print(f"{key:<22}" + "  ".join(f"{k} {v:6.2f}" for k, v in res[key].items()))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
