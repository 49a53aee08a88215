"""Each benchmark runs end to end at a smoke size, checks its own answers, and ends with one JSON object holding
the fields its docs quote (the full sizes, and the speeds, are not CI's business)."""

import json
import math
import os
import pathlib
import subprocess
import sys

BENCH = pathlib.Path(__file__).parent.parent / "benchmarks"

TIMES = {
    "inference.py": ["filter_s", "calculi_filter_s", "calculi_filter_cost_vs_gaussian", "pair_gaussian_filter_cpu_s",
                     "calculi_filter_cpu_s", "calculi_filter_cpu_vs_gaussian", "calculi_outliers_filter_cpu_vs_gaussian", "filter_joint_s", "smooth_s",
                     "smooth_joint_s", "log_likelihood_s", "viterbi_s", "viterbi_cpu_s",
                     "online_step_ms_20_pairs", "dynamax_filter_s", "dynamax_smooth_s", "filter_speedup_vs_dynamax",
                     "filter_joint_speedup_vs_dynamax", "smooth_speedup_vs_dynamax",
                     "smooth_joint_speedup_vs_dynamax", "filter_cpu_s", "dynamax_filter_cpu_s",
                     "filter_cpu_speedup_vs_dynamax", "smooth_cpu_speedup_vs_dynamax", "matmul_gflops", "filter_floor_s", "filter_vs_floor"],
    "em.py": ["ours_em_iteration_s", "ours_first_iteration_s", "ours_peak_rss_mb", "dynamax_em_iteration_s",
              "dynamax_peak_rss_mb", "em_speedup_vs_dynamax", "memory_ratio_vs_dynamax"],
    "qsrlib_speed.py": ["vectorised_s", "loop_s", "ratio", "min_ratio", "strings_ratio"],
    "qsrlib_cli.py": ["slowest_s"],
    "startup.py": [],
    "scaling.py": [],  # its parts and its dense peer: tests/test_scaling_smoke.py
    "perception.py": ["segmentation_fps", "segmentation_ms_per_frame", "metrics_fps", "metrics_ms_per_frame"],
    "segmenter.py": [f"{name}_{unit}" for name in ("class_logits_decode", "class_logits_floor", "yolo_seg_decode",
                                                   "simkitchen_decode", "simkitchen_class_maps", "onnxruntime",
                                                   "segment") for unit in ("ms", "cpu_ms")],
}


def _run(script, args):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(BENCH.parent))
    out = subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True, text=True, env=env,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    missing = [k for k in TIMES[script] if k not in result]
    assert not missing, f"{script}: the JSON lacks {missing}"
    for k in TIMES[script]:  # measured, so finite and positive (their size is not checked)
        assert math.isfinite(result[k]) and result[k] > 0, (k, result[k])
    return result


def test_inference_benchmark_engines_agree():
    r = _run("inference.py", ["--batch", "4", "--steps", "20", "--repeats", "1"])
    assert (r["batch"], r["steps"], r["states"]) == (4, 20, 675)
    assert r["loglik_match"] is True and r["max_rel_loglik_diff"] < 1e-4
    # the posteriors themselves, not only the likelihood: dynamax's joint marginals [B, T, 675] to float32 accuracy
    assert r["marginals_match"] is True
    assert r["max_abs_filter_marginal_diff"] < 1e-3 and r["max_abs_smooth_marginal_diff"] < 1e-3


def test_em_benchmark_engines_agree():
    r = _run("em.py", ["--batch", "4", "--steps", "20"])
    # both E-steps give the same log-likelihood of the data under the starting model
    assert r["loglik_match"] is True and r["loglik_at_init_rel_diff"] < 1e-4
    assert math.isfinite(r["ours_loglik"]) and r["ours_loglik"] != r["ours_loglik_at_init"]  # EM moved the model


def test_qsrlib_benchmark_rows():
    # the script exits non-zero unless the vectorised and the loop rows (and strings) are identical
    r = _run("qsrlib_speed.py", ["--frames", "200", "--repeat", "1"])
    assert r["frames"] == 200 and r["pairs"] == 6
    assert set(r["calculi"]) >= {"rcc8", "qtcbs", "argd"} and all(c["rows"] > 0 for c in r["calculi"].values())


def test_perception_benchmark_sees_the_objects():
    r = _run("perception.py", ["--frames", "4", "--width", "320", "--height", "240"])
    assert (r["frames"], r["width"], r["height"], r["pairs"]) == (4, 320, 240, 20)
    assert r["mean_detections"] >= 3  # the shipped segmenter finds objects in the SimKitchen frames
    assert set(r["metrics_stage_ms"]) == {"detections", "tracking", "clouds_and_m1"}


def test_segmenter_benchmark_decodes_its_inputs():
    r = _run("segmenter.py", ["--runs", "2"])
    assert r["class_logits_detections"] == 8  # the 8 synthetic objects
    assert r["yolo_seg_detections"] >= 10  # the 10 synthetic objects survive NMS
    assert r["simkitchen_logits_shape"] == [1, 10, 120, 160] and r["simkitchen_detections"] >= 5


def test_every_benchmark_has_a_smoke_test():
    assert sorted(p.name for p in BENCH.glob("*.py")) == sorted(TIMES)


def test_qsrlib_cli_benchmark_formats_agree():
    # the script exits non-zero unless the JSON and CSV traces give the same relations for every calculus
    r = _run("qsrlib_cli.py", ["--frames", "200", "--repeat", "1"])
    assert set(r["calculi"]) == {"rcc5", "rcc8", "qtcbs", "qtccs", "argd"}
    assert all(c["rows"] > 0 for c in r["calculi"].values())


def test_startup_benchmark_times_every_command():
    r = _run("startup.py", ["--repeat", "1"])
    assert any("second run" in k for k in r["seconds"]) and all(v > 0 for v in r["seconds"].values())
