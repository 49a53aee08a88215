"""How the cost grows: with the joint state size K, the recording length T and the batch B (issue #14).

    OPENBLAS_NUM_THREADS=1 python benchmarks/scaling.py size   [--batch 100] [--steps 120] [--specs ...]
    OPENBLAS_NUM_THREADS=1 python benchmarks/scaling.py length [--lengths 10000 100000 1000000]
    OPENBLAS_NUM_THREADS=1 python benchmarks/scaling.py batch  [--batches 1 10 100 1000 10000]
    python benchmarks/scaling.py plot out/bench/scaling.jsonl --out docs/img
    ... --smoke   (tiny sizes, in one process; what CI runs)

size: the specs of SPECS (qsrnet 675 states; RCC-8 x QTC-27 x QDC-5 = 1080; RCC-8 x QTC_C-81 x QDC-5 = 3240;
qsrnet plus a 3-label contact variable C with kinematic edges R' | R, Q, C and C' | C, R = 2025), each with
one Gaussian over m1..m5 per joint state so that dynamax's dense GaussianHMM is the same model. Per spec:
filter (per-variable marginals), smoother, one EM iteration, ours and dynamax's dense model.
length: qsrnet, one recording of T steps with 30 % of the steps' metrics missing: filter, smoother and the
log-likelihood (finite?), ours only (dynamax has no missing data).
batch: qsrnet, T = 120, B sequences: filter.
Each measurement runs in its own subprocess (peak memory = its VmHWM) under --timeout seconds; a run that
times out or dies (e.g. out of memory) is recorded as such, not dropped. Each result is one JSON line appended
to --results (default out/bench/scaling.jsonl) and printed.
Expected growth: the factored engine's step costs O(sum over variables of K * n_v * parents' size) (for qsrnet
K (5 + 27 + 5)), the dense HMM's O(K^2); memory of the filter O(B K) per step plus the per-variable outputs
[B, T, sum n_v]; the smoother's the same plus O(B T K) up to messages.SMOOTH_BYTES of [T, B, K], checkpointed
beyond (O((T / C + C) B K), C about sqrt(T)).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy/jax load: OpenBLAS threads fight XLA's

RCC8 = ("DC", "EC", "PO", "EQ", "TPP", "NTPP", "TPPi", "NTPPi")
QTC_C81 = tuple(",".join(s) for s in itertools.product("-0+", repeat=4))
SPECS = ("qsrnet", "rcc8", "rcc8-qtcc", "contact")
OPS = ("filter", "smooth", "em")
MISSING_SHARE = 0.3
TILE = 10_000  # longer recordings repeat a sampled TILE-step one


def build_spec(name: str):
    """The benchmark spec called `name` (one of SPECS)."""
    from qsr_kinematics.spec import ModelSpec, ObservationGroup, Variable, qsrnet

    if name == "qsrnet":
        return qsrnet()
    if name == "rcc8":
        return qsrnet(rcc_labels=RCC8)
    if name == "rcc8-qtcc":
        return qsrnet(rcc_labels=RCC8, qtc_labels=QTC_C81)
    if name == "contact":
        base = qsrnet()
        r, q, d = base.variables
        variables = (Variable("R", r.labels, ("R", "Q", "C"), "rcc"), Variable("Q", q.labels, ("Q",), "qtc"),
                     Variable("D", d.labels, ("D", "Q"), "qdc"),
                     Variable("C", ("free", "touch", "hold"), ("C", "R"), "contact"))
        group = ObservationGroup("metrics", base.observations[0].metrics, ("R", "Q", "D", "C"), "full")
        return ModelSpec("qsrnet-contact", variables, (group,), initial="joint")
    raise SystemExit(f"spec: expected one of {list(SPECS)}, got {name!r}")


def dense_transition(spec, params):
    """The K x K matrix of a factored transition: T[z, z'] = prod_v T_v[z'_v | parents_v(z)] (the dense peer)."""
    import numpy as np

    sizes = spec.sizes
    states = np.indices(sizes).reshape(len(sizes), -1)  # [V, K], C order = the engine's joint index
    out = np.ones((states.shape[1], states.shape[1]))
    for v, var in enumerate(spec.variables):
        table = np.asarray(params.transitions[v], np.float64)  # [*parent sizes, n_v]
        rows = table[tuple(states[spec.index(p)] for p in var.parents)]  # [K, n_v]: T_v[. | parents(z)]
        out *= rows[:, states[v]]
    return out.astype(np.float32)


def dynamax_peer(spec, params):
    """dynamax's GaussianHMM equal to a spec with one full-covariance Gaussian group over all variables."""
    import jax
    import jax.numpy as jnp
    from dynamax.hidden_markov_model import GaussianHMM

    from qsr_kinematics.params import full_covariance

    k, group = spec.num_states, spec.observations[0]
    d = len(group.metrics)
    hmm = GaussianHMM(k, d)
    cov = full_covariance("full", jnp.asarray(params.observations[0].cov), spec.sizes, d).reshape(k, d, d)
    dparams, props = hmm.initialize(jax.random.PRNGKey(0), initial_probs=jnp.asarray(params.initial[0]).reshape(k),
                                    transition_matrix=jnp.asarray(dense_transition(spec, params)),
                                    emission_means=jnp.asarray(params.observations[0].mean).reshape(k, d),
                                    emission_covariances=cov)
    return hmm, dparams, props


def _peak_rss_mb() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _data(spec, batch: int, steps: int, missing: float):
    import numpy as np

    from qsr_kinematics.sampling import random_params, sample

    params = random_params(spec, seed=0)
    if steps > TILE:  # long recordings: sample TILE steps and tile them (same cost; the sampler's memory stays
        _, short, _ = sample(spec, params, batch, TILE, seed=1)  # out of the engine's peak)
        metrics = np.tile(short, (1, -(-steps // TILE), 1))[:, :steps]
    else:
        _, metrics, _ = sample(spec, params, batch, steps, seed=1)
    if missing:
        rng = np.random.default_rng(2)
        metrics = metrics.copy()
        metrics[rng.random(metrics.shape[:2]) < missing] = np.nan
    return params, metrics


def _timed(fn, repeats: int) -> tuple[float, object]:
    import jax

    out = jax.block_until_ready(fn())  # warm-up (compile)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def measure(job: dict) -> dict:
    """One measurement (job: spec, engine "ours"|"dynamax", op, batch, steps, missing, repeats) -> its result."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    spec = build_spec(job["spec"])
    params, metrics = _data(spec, job["batch"], job["steps"], job["missing"])
    out = {**job, "states": spec.num_states, "data_peak_rss_mb": _peak_rss_mb()}
    if job["engine"] == "ours":
        from qsr_kinematics.inference import engine_for

        engine = engine_for(spec)
        if job["op"] == "em":
            from qsr_kinematics.learning.em import EMOptions, array_source, estep, mstep, prepare_source

            src = array_source(metrics, batch_size=256)
            prep = prepare_source(spec, src)

            def fn():
                stats = estep(spec, params, src, prep.centres, shard=True, engine=engine)
                return mstep(spec, params, stats, prep.hyper, prep.centres, EMOptions().prior)
        else:
            fn = {"filter": lambda: engine.filter(params, metrics), "smooth": lambda: engine.smooth(params, metrics),
                  "loglik": lambda: engine.log_likelihood(params, metrics)}[job["op"]]
        seconds, result = _timed(fn, job["repeats"])
        if job["op"] == "loglik":
            out["log_likelihood_finite"] = bool(np.isfinite(np.asarray(result)).all())
    else:
        from dynamax.hidden_markov_model.inference import hmm_two_filter_smoother

        hmm, dparams, props = dynamax_peer(spec, params)
        x = jnp.asarray(metrics)
        if job["op"] == "filter":
            run = jax.jit(jax.vmap(lambda e: hmm.filter(dparams, e).filtered_probs))
            fn = lambda: run(x)  # noqa: E731
        elif job["op"] == "smooth":
            # the undecorated two-filter smoother inside our own jit, without the K x K pairwise sums
            two_filter = hmm_two_filter_smoother.__wrapped__
            run = jax.jit(jax.vmap(lambda e: two_filter(*hmm._inference_args(dparams, e, None),
                                                        compute_trans_probs=False).smoothed_probs))
            fn = lambda: run(x)  # noqa: E731
        else:
            fn = lambda: hmm.fit_em(dparams, props, x, num_iters=1, verbose=False)[0]  # noqa: E731
        seconds, _ = _timed(fn, job["repeats"])
    out.update(seconds=seconds, peak_rss_mb=_peak_rss_mb(), status="ok")
    return out


def run_job(job: dict, timeout: float, in_process: bool) -> dict:
    """measure(job) in a subprocess (its own peak memory) under a timeout; the failure recorded, not raised."""
    if in_process:
        return measure(job)
    cmd = [sys.executable, os.path.abspath(__file__), "worker", json.dumps(job)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                              env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
    except subprocess.TimeoutExpired:
        return {**job, "status": f"timeout after {timeout:.0f} s"}
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1:] or [f"exit status {proc.returncode}"]
        return {**job, "status": f"failed ({proc.returncode}): {tail[0][:200]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def jobs_for(args) -> list[dict]:
    base = {"repeats": args.repeats}
    if args.part == "size":
        engines = ("ours",) if args.no_dynamax else ("ours", "dynamax")
        return [{**base, "part": "size", "spec": s, "engine": e, "op": op, "batch": args.batch, "steps": args.steps,
                 "missing": 0.0} for s in args.specs for op in OPS for e in engines]
    if args.part == "length":
        return [{**base, "part": "length", "spec": "qsrnet", "engine": "ours", "op": op, "batch": 1, "steps": t,
                 "missing": MISSING_SHARE} for t in args.lengths for op in ("loglik", "filter", "smooth")]
    return [{**base, "part": "batch", "spec": "qsrnet", "engine": "ours", "op": "filter", "batch": b,
             "steps": args.steps, "missing": 0.0} for b in args.batches]


def describe(r: dict) -> str:
    what = f"{r['part']:<6} {r['spec']:<9} {r['engine']:<7} {r['op']:<6} B={r['batch']:<6} T={r['steps']:<8}"
    if r["status"] != "ok":
        return f"{what} {r['status']}"
    extra = "" if "log_likelihood_finite" not in r else f" loglik finite={r['log_likelihood_finite']}"
    return (f"{what} K={r['states']:<5} {r['seconds'] * 1e3:10.1f} ms  peak {r['peak_rss_mb']:7.0f} MB "
            f"(data {r['data_peak_rss_mb']:.0f} MB){extra}")


def plot(results_path: str, out_dir: str) -> list[Path]:
    """Log-log figures of the results file: time and peak memory against K (size), T (length), B (batch)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in Path(results_path).read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r.get("status") == "ok"]
    out, written = Path(out_dir), []
    out.mkdir(parents=True, exist_ok=True)
    for part, x, label in (("size", "states", "joint states K"), ("length", "steps", "steps T (one recording)"),
                           ("batch", "batch", "sequences B")):
        sel = [r for r in rows if r["part"] == part]
        if not sel:
            continue
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for key in sorted({(r["engine"], r["op"]) for r in sel}):
            pts = sorted((r[x], r["seconds"], r["peak_rss_mb"]) for r in sel if (r["engine"], r["op"]) == key)
            style = "-o" if key[0] == "ours" else "--s"
            axes[0].loglog([p[0] for p in pts], [p[1] for p in pts], style, label=" ".join(key))
            axes[1].loglog([p[0] for p in pts], [p[2] for p in pts], style, label=" ".join(key))
        for ax, ylabel in zip(axes, ("seconds (median)", "peak memory (MB)"), strict=True):
            ax.set_xlabel(label)
            ax.set_ylabel(ylabel)
            ax.grid(True, which="both", alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"scaling with {label}")
        fig.tight_layout()
        path = out / f"scaling_{part}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("part", choices=["size", "length", "batch", "plot", "worker"])
    ap.add_argument("job", nargs="?", help=argparse.SUPPRESS)  # worker: the job; plot: the results file
    ap.add_argument("--specs", nargs="+", default=list(SPECS), choices=SPECS)
    ap.add_argument("--batch", type=int, default=100, help="size: sequences (default 100)")
    ap.add_argument("--steps", type=int, default=120, help="size / batch: steps per sequence (default 120)")
    ap.add_argument("--lengths", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 10, 100, 1000, 10_000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per measurement (default 600)")
    ap.add_argument("--no-dynamax", action="store_true")
    ap.add_argument("--results", default="out/bench/scaling.jsonl")
    ap.add_argument("--out", default="docs/img", help="plot: folder of the PNGs")
    ap.add_argument("--smoke", action="store_true", help="tiny sizes, one process, no results file (CI)")
    args = ap.parse_args(argv)
    if args.part == "worker":
        print(json.dumps(measure(json.loads(args.job))))
        return 0
    if args.part == "plot":
        for path in plot(args.job or args.results, args.out):
            print(path)
        return 0
    if args.smoke:
        args.batch, args.steps, args.repeats = 2, 8, 1
        args.lengths, args.batches = [64], [1]  # one shape: length's and batch's filters share one compile
        if args.part == "batch":
            args.steps = 64
        args.specs = [s for s in args.specs if s == "contact"]  # the four-variable path; qsrnet is benchmarked
    results = Path(args.results)
    if not args.smoke:
        results.parent.mkdir(parents=True, exist_ok=True)
    for job in jobs_for(args):
        r = run_job(job, args.timeout, args.smoke)
        print(describe(r), flush=True)
        if not args.smoke:
            with results.open("a") as f:
                f.write(json.dumps(r) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
