"""Inference speed: this engine against dynamax 1.0.x (GaussianHMM, equivalent dense transition), one run.

    OPENBLAS_NUM_THREADS=1 python benchmarks/inference.py [--batch 1000] [--steps 120] [--repeats 3]

Times, after JIT warm-up (medians): filter end to end (emissions included), smoothed marginals, Viterbi, and one
OnlineFilter step for 20 pairs, in wall and process-CPU time; ours and dynamax's rows timed in turn within each
repeat (and, in a loop of their own, the calculi preset's filter against the Gaussian preset's). Checks both
engines give the same log-likelihoods and the same filtered and smoothed joint marginals (loglik_match,
marginals_match). The filter against its arithmetic
floor (filter_flops at the rate of a 2048^3 float32 matmul in the same run): filter_vs_floor. Last line: one
JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy/jax load: OpenBLAS threads fight XLA's

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from qsr_kinematics.inference import (
    OnlineFilter,  # noqa: E402
    engine_for,  # noqa: E402
)
from qsr_kinematics.model_io import Model  # noqa: E402
from qsr_kinematics.params import full_covariance  # noqa: E402
from qsr_kinematics.sampling import random_params, sample  # noqa: E402
from qsr_kinematics.spec import qsrnet  # noqa: E402

MARGINAL_TOLERANCE = 1e-3  # float32 joint marginals of two exact engines (max abs difference over [B, T, K])


def timed(fn, repeats):
    jax.block_until_ready(fn())  # warm-up (compile)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def timed_alternating(fns: dict, repeats, settle: bool = False):
    """The median wall and process-CPU seconds of each fn, after a warm-up each, timed in turn within every
    repeat (a comparison on a shared machine: each repeat's load falls on every fn alike). Returns
    {name: (wall_s, cpu_s)}; CPU time (all of XLA's threads) measures the work, wall time also the waiting.
    settle: one untimed call of the same fn just before each timed one, so that no fn is timed on the caches
    and freed pages another fn left (timed in turn without it, our 0.1 s filter took 1.2x its time in a loop
    of its own; with it, what is left of that could not be told apart from the host's drift)."""
    for fn in fns.values():
        jax.block_until_ready(fn())
    wall, cpu = {k: [] for k in fns}, {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            if settle:
                jax.block_until_ready(fn())
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(fn())
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return {k: (statistics.median(wall[k]), statistics.median(cpu[k])) for k in fns}


def dense_transition(spec, params):
    """The K x K matrix of the factored transition, for the dense peer only."""
    sizes = spec.sizes
    r, q, d = (np.asarray(t, dtype=np.float64) for t in params.transitions)
    # T[(r,q,d),(r',q',d')] = R(r'|r,q) Q(q'|q) D(d'|d,q)
    t = np.einsum("aqx,qy,bqz->aqbxyz", r, q, d)
    k = int(np.prod(sizes))
    return t.reshape(k, k).astype(np.float32)


def dynamax_peer(spec, params):
    """dynamax's GaussianHMM equivalent to the qsrnet model: (hmm, its params, its props)."""
    from dynamax.hidden_markov_model import GaussianHMM

    k = spec.num_states
    hmm = GaussianHMM(k, 5)
    cov = full_covariance("full", jnp.asarray(params.observations[0].cov), spec.sizes, 5).reshape(k, 5, 5)
    dparams, props = hmm.initialize(jax.random.PRNGKey(0), initial_probs=jnp.asarray(params.initial[0]).reshape(k),
                                    transition_matrix=jnp.asarray(dense_transition(spec, params)),
                                    emission_means=jnp.asarray(params.observations[0].mean).reshape(k, 5),
                                    emission_covariances=cov)
    return hmm, dparams, props


def matmul_rate(n: int = 2048, repeats: int = 5) -> float:
    """This machine's practical float32 peak: FLOP/s of one n x n x n matmul under XLA (median)."""
    a = jnp.ones((n, n), jnp.float32)
    mm = jax.jit(lambda x: x @ x)
    return 2.0 * n**3 / timed(lambda: mm(a), repeats)


def filter_flops(spec, batch: int, steps: int) -> float:
    """The filter's arithmetic floor in FLOPs: per sequence and step, a factored predict that sums out each
    variable's old value once (2 K sum_v n_v, the findings note's 2K(5 + 5 + 27) for qsrnet) plus each
    Gaussian group's log-densities of all its configurations as one product over the 1 + d + d(d + 1)/2
    quadratic features (2 F S). Element-wise work (exp, normalising) is not counted."""
    k = spec.num_states
    predict = 2 * k * sum(spec.sizes)
    emissions = 0
    for group in spec.observations:
        d = len(group.metrics)
        configs = int(np.prod([spec.sizes[spec.index(v)] for v in group.given]))
        emissions += 2 * (1 + d + d * (d + 1) // 2) * configs
    return float(batch * steps * (predict + emissions))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-dynamax", action="store_true", help="time this engine only")
    args = ap.parse_args(argv)
    spec = qsrnet()
    params = random_params(spec, seed=0)
    _, metrics, _ = sample(spec, params, args.batch, args.steps, seed=1)
    engine = engine_for(spec)
    res = {"batch": args.batch, "steps": args.steps, "states": spec.num_states, "device": jax.devices()[0].platform}
    # filter / smooth: per-variable marginals (what the library returns by default); *_joint: the full joint
    # [B, T, K] array, the same output as dynamax's filtered_probs / smoothed_probs.
    # the calculi preset (noisy thresholds + a Student-t contact group) on the same metrics, timed in turn with
    # the Gaussian preset's filter
    # (and with two-scale threshold noise, outliers=True, as the preset for perceived tables has)
    calculi, robust = qsrnet(observations="calculi"), qsrnet(observations="calculi", outliers=True)
    calculi_params, robust_params = random_params(calculi, seed=0), random_params(robust, seed=0)
    calculi_engine, robust_engine = engine_for(calculi), engine_for(robust)
    pair = timed_alternating({"gaussian": lambda: engine.filter(params, metrics),
                              "calculi": lambda: calculi_engine.filter(calculi_params, metrics),
                              "outliers": lambda: robust_engine.filter(robust_params, metrics)}, args.repeats)
    res["pair_gaussian_filter_s"], res["pair_gaussian_filter_cpu_s"] = pair["gaussian"]
    res["calculi_filter_s"], res["calculi_filter_cpu_s"] = pair["calculi"]
    res["calculi_outliers_filter_s"], res["calculi_outliers_filter_cpu_s"] = pair["outliers"]
    res["calculi_outliers_filter_cpu_vs_gaussian"] = res["calculi_outliers_filter_cpu_s"] / res["pair_gaussian_filter_cpu_s"]
    res["calculi_filter_cost_vs_gaussian"] = res["calculi_filter_s"] / res["pair_gaussian_filter_s"]
    res["calculi_filter_cpu_vs_gaussian"] = res["calculi_filter_cpu_s"] / res["pair_gaussian_filter_cpu_s"]
    print(f"filter, in turn: qsrnet {res['pair_gaussian_filter_s'] * 1e3:.1f} ms, qsrnet-calculi "
          f"{res['calculi_filter_s'] * 1e3:.1f} ms -> {res['calculi_filter_cost_vs_gaussian']:.2f}x the Gaussian "
          f"preset's cost (CPU time {res['pair_gaussian_filter_cpu_s'] * 1e3:.0f} / "
          f"{res['calculi_filter_cpu_s'] * 1e3:.0f} ms: {res['calculi_filter_cpu_vs_gaussian']:.2f}x); with two-scale "
          f"threshold noise {res['calculi_outliers_filter_s'] * 1e3:.1f} ms (CPU "
          f"{res['calculi_outliers_filter_cpu_vs_gaussian']:.2f}x the Gaussian's)")
    # ours and dynamax's rows timed in turn within every repeat (timed_alternating): this host's compute rate
    # drifts within seconds (dynamax's filter measured 1.4 to 3.0 s in one day), so a ratio of medians taken
    # a minute apart moved by up to 1.5x between runs; in turn, each repeat's state falls on both alike
    ours = {"filter": lambda: engine.filter(params, metrics), "filter_joint": lambda: engine.filter_joint(params, metrics),
            "smooth": lambda: engine.smooth(params, metrics), "smooth_joint": lambda: engine.smooth_joint(params, metrics),
            "log_likelihood": lambda: engine.log_likelihood(params, metrics),
            "viterbi": lambda: engine.viterbi(params, metrics)}  # no peer row: dynamax's takes minutes at B = 1000
    peers = {}
    if not args.no_dynamax:
        from dynamax.hidden_markov_model.inference import hmm_two_filter_smoother

        hmm, dparams, _ = dynamax_peer(spec, params)
        x = jnp.asarray(metrics)
        d_filter = jax.jit(jax.vmap(lambda e: hmm.filter(dparams, e).marginal_loglik))
        d_filter_full = jax.jit(jax.vmap(lambda e: hmm.filter(dparams, e).filtered_probs))

        # dynamax 1.0.3 jits this function without marking compute_trans_probs static, so call the
        # undecorated function inside our own jit to get smoothed marginals without the K x K pairwise sums.
        two_filter = hmm_two_filter_smoother.__wrapped__

        def smooth_one(e):
            post = two_filter(*hmm._inference_args(dparams, e, None), compute_trans_probs=False)
            return post.smoothed_probs

        d_smooth = jax.jit(jax.vmap(smooth_one))
        peers = {"dynamax_filter": lambda: d_filter_full(x), "dynamax_smooth": lambda: d_smooth(x)}
    for name, (wall, cpu) in timed_alternating({**ours, **peers}, args.repeats, settle=True).items():
        res[f"{name}_s"], res[f"{name}_cpu_s"] = wall, cpu
    # the floor: the filter's counted arithmetic at this machine's matmul rate, measured in the same run
    flops = filter_flops(spec, args.batch, args.steps)
    res["matmul_gflops"] = matmul_rate() / 1e9
    res["filter_floor_s"] = flops / (res["matmul_gflops"] * 1e9)
    res["filter_vs_floor"] = res["filter_s"] / res["filter_floor_s"]
    print(f"floor  : {flops / 1e9:.2f} GFLOP at {res['matmul_gflops']:.0f} "
          f"GFLOP/s (2048^3 matmul) = {res['filter_floor_s'] * 1e3:.1f} ms; the filter takes "
          f"{res['filter_vs_floor']:.2f}x that")
    ll_ours = np.asarray(engine.log_likelihood(params, metrics))

    online = OnlineFilter(Model(spec, params), 20)
    step_metrics = np.resize(metrics[:, 0], (20, metrics.shape[-1]))  # 20 pairs even for a smaller batch
    online.step(step_metrics)
    n = 200
    t0 = time.perf_counter()
    for _ in range(n):
        online.step(step_metrics)
    res["online_step_ms_20_pairs"] = (time.perf_counter() - t0) / n * 1e3

    if peers:
        ll_dyn = np.asarray(d_filter(x))
        res["max_abs_loglik_diff"] = float(np.max(np.abs(ll_dyn - ll_ours)))
        res["max_rel_loglik_diff"] = float(np.max(np.abs(ll_dyn - ll_ours) / np.maximum(1.0, np.abs(ll_dyn))))
        res["loglik_match"] = bool(res["max_rel_loglik_diff"] < 1e-4)
        # the same posteriors, not only the same likelihood: joint marginals [B, T, K] of both engines
        res["max_abs_filter_marginal_diff"] = float(jnp.max(jnp.abs(
            engine.filter_joint(params, metrics).marginals - d_filter_full(x))))
        res["max_abs_smooth_marginal_diff"] = float(jnp.max(jnp.abs(engine.smooth_joint(params, metrics).marginals
                                                                    - d_smooth(x))))
        res["marginals_match"] = bool(max(res["max_abs_filter_marginal_diff"],
                                          res["max_abs_smooth_marginal_diff"]) < MARGINAL_TOLERANCE)
        for name in ("filter", "smooth"):
            peer = res[f"dynamax_{name}_s"]
            res[f"{name}_speedup_vs_dynamax"] = peer / res[f"{name}_s"]
            res[f"{name}_joint_speedup_vs_dynamax"] = peer / res[f"{name}_joint_s"]
            # the work, all threads counted (both engines use both cores; a ratio less moved by waiting)
            res[f"{name}_cpu_speedup_vs_dynamax"] = res[f"dynamax_{name}_cpu_s"] / res[f"{name}_cpu_s"]
            print(f"{name:<7}: ours {res[f'{name}_s'] * 1e3:8.1f} ms (per-variable marginals), "
                  f"{res[f'{name}_joint_s'] * 1e3:8.1f} ms (joint [B,T,K]); dynamax {peer * 1e3:8.1f} ms (joint) "
                  f"-> speed-up {res[f'{name}_speedup_vs_dynamax']:.1f}x / "
                  f"{res[f'{name}_joint_speedup_vs_dynamax']:.1f}x (CPU time {res[f'{name}_cpu_s'] * 1e3:.0f} / "
                  f"{res[f'dynamax_{name}_cpu_s'] * 1e3:.0f} ms: {res[f'{name}_cpu_speedup_vs_dynamax']:.1f}x)")
        print(f"log-likelihood: max |diff| {res['max_abs_loglik_diff']:.2e} (relative "
              f"{res['max_rel_loglik_diff']:.2e}) -> match = {res['loglik_match']}")
        print(f"marginals: max |diff| filter {res['max_abs_filter_marginal_diff']:.2e}, smooth "
              f"{res['max_abs_smooth_marginal_diff']:.2e} -> match = {res['marginals_match']}")
    print(f"viterbi: ours {res['viterbi_s'] * 1e3:.1f} ms (CPU {res['viterbi_cpu_s'] * 1e3:.0f} ms)")
    print(f"online step, 20 pairs: {res['online_step_ms_20_pairs']:.3f} ms")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
