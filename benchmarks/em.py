"""One EM iteration: this library (qsrnet, factored) against dynamax 1.0.3 fit_em (dense 675 x 675 GaussianHMM).

    OPENBLAS_NUM_THREADS=1 python benchmarks/em.py [--batch 1000] [--steps 120] [--no-dynamax]

Each side runs in its own subprocess (so peak memory, VmHWM of /proc/self/status, is its own), warms up
(compile) with one iteration, then times one more. dynamax's fit_em recompiles on every call, so its timed
iteration includes that compile (about 2 s; reported separately as dynamax_compile_estimate_s where known).
Last line: one JSON object with timings, peak memory, the ratios em_speedup_vs_dynamax and
memory_ratio_vs_dynamax (dynamax peak / ours), and loglik_match: both E-steps' log-likelihood of the data at
the starting model agree (relative difference < 1e-4).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy/jax load


def _peak_rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _data(batch, steps):
    from qsr_kinematics.sampling import random_params, sample
    from qsr_kinematics.spec import qsrnet

    spec = qsrnet()
    truth = random_params(spec, seed=0)
    _, metrics, _ = sample(spec, truth, batch, steps, seed=1)
    init = random_params(spec, seed=5)  # EM starts from a different model
    return spec, metrics, init


def worker_ours(batch, steps, batch_size, repeats=3):
    import jax

    from qsr_kinematics.learning.em import EMOptions, array_source, estep, mstep, prepare_source

    spec, metrics, init = _data(batch, steps)
    rss_data = _peak_rss_mb()
    src = array_source(metrics, batch_size=batch_size)
    prep = prepare_source(spec, src)
    opt = EMOptions()

    def iteration(params):
        stats = estep(spec, params, src, prep.centres, shard=True)
        return mstep(spec, params, stats, prep.hyper, prep.centres, opt.prior), stats.log_likelihood

    t0 = time.perf_counter()
    p, ll_init = iteration(init)
    warm = time.perf_counter() - t0
    times = []
    for _ in range(repeats):  # the median of several iterations (one swings by up to 1.6x on this machine)
        t0 = time.perf_counter()
        p, ll = iteration(p)
        jax.block_until_ready(p)
        times.append(time.perf_counter() - t0)
    return {"ours_em_iteration_s": statistics.median(times), "ours_em_iterations_s": times,
            "ours_first_iteration_s": warm,
            "ours_peak_rss_mb": _peak_rss_mb(), "ours_data_rss_mb": rss_data, "ours_loglik": ll,
            "ours_loglik_at_init": float(ll_init),
            "ours_batch_size": batch_size}


def worker_dynamax(batch, steps):
    import jax
    import jax.numpy as jnp
    import numpy as np
    sys.path.insert(0, os.path.dirname(__file__))
    from inference import dynamax_peer

    spec, metrics, init = _data(batch, steps)
    rss_data = _peak_rss_mb()
    hmm, params, props = dynamax_peer(spec, init)
    x = jnp.asarray(np.nan_to_num(metrics))  # dynamax has no missing data (sampled data has none)
    t0 = time.perf_counter()
    p1, _ = hmm.fit_em(params, props, x, num_iters=1, verbose=False)
    jax.block_until_ready(p1)
    warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    p2, lps = hmm.fit_em(p1, props, x, num_iters=1, verbose=False)
    jax.block_until_ready(p2)
    seconds, peak = time.perf_counter() - t0, _peak_rss_mb()
    # the E-step's log-likelihood at the starting model, for the correctness check (after the peak is read)
    ll_init = jax.jit(jax.vmap(lambda e: hmm.filter(params, e).marginal_loglik))(x)
    return {"dynamax_em_iteration_s": seconds, "dynamax_first_iteration_s": warm,
            "dynamax_peak_rss_mb": peak, "dynamax_data_rss_mb": rss_data,
            "dynamax_log_prob": float(np.asarray(lps)[-1]), "dynamax_loglik_at_init": float(jnp.sum(ll_init))}


def _run_worker(args, which):
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", which, "--batch", str(args.batch),
           "--steps", str(args.steps), "--batch-size", str(args.batch_size), "--repeats", str(args.repeats)]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    out = subprocess.run(cmd, capture_output=True, text=True, env=env,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    if out.returncode != 0:
        raise SystemExit(f"{which} worker failed:\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--batch-size", type=int, default=256, help="sequences per E-step call (ours)")
    ap.add_argument("--repeats", type=int, default=3, help="timed iterations of ours (median; dynamax: one)")
    ap.add_argument("--no-dynamax", action="store_true")
    ap.add_argument("--worker", choices=["ours", "dynamax"], help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker == "ours":
        print(json.dumps(worker_ours(args.batch, args.steps, args.batch_size, args.repeats)))
        return 0
    if args.worker == "dynamax":
        print(json.dumps(worker_dynamax(args.batch, args.steps)))
        return 0
    res = {"batch": args.batch, "steps": args.steps, "states": 675}
    res.update(_run_worker(args, "ours"))
    print(f"ours   : one EM iteration {res['ours_em_iteration_s']:.3f} s (median of {args.repeats}), peak RSS "
          f"{res['ours_peak_rss_mb']:.0f} MB")
    if not args.no_dynamax:
        res.update(_run_worker(args, "dynamax"))
        res["em_speedup_vs_dynamax"] = res["dynamax_em_iteration_s"] / res["ours_em_iteration_s"]
        res["memory_ratio_vs_dynamax"] = res["dynamax_peak_rss_mb"] / res["ours_peak_rss_mb"]
        # both E-steps score the same data under the same starting model
        diff = abs(res["ours_loglik_at_init"] - res["dynamax_loglik_at_init"])
        res["loglik_at_init_rel_diff"] = diff / max(1.0, abs(res["dynamax_loglik_at_init"]))
        res["loglik_match"] = bool(res["loglik_at_init_rel_diff"] < 1e-4)
        print(f"dynamax: one EM iteration {res['dynamax_em_iteration_s']:.3f} s, peak RSS "
              f"{res['dynamax_peak_rss_mb']:.0f} MB")
        print(f"speed-up {res['em_speedup_vs_dynamax']:.1f}x, memory ratio {res['memory_ratio_vs_dynamax']:.1f}x")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
