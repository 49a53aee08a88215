"""The `qsrk` command line. Errors in user input print one line and exit with status 2."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import signal
import sys
import threading

from .errors import QSRKError
from .processes import join_processes

# Modules that add their own sub-commands: each has register(subparsers) -> sets func=run(args) -> int. The core's
# own are named here; other packages (perception, experiments, a user's plugin) declare theirs as entry points of
# COMMAND_GROUP, so the core imports neither of them.
CORE_COMMAND_MODULES: tuple[str, ...] = ("qsr_kinematics.qsrlib.cli",)
COMMAND_GROUP = "qsr_kinematics.commands"


BAYES_ONLY = ("samples", "warmup")
ITERATIVE_ONLY = ("init", "restarts", "max_iters", "tol")
INITS = ("thresholds", "kmeans", "labels", "random")  # learning.fit.INITS, spelt out: the CLI starts without jax
# The estimator's settings (docs/learning.md, "Estimator settings"): flag -> (SupervisedOptions field,
# PriorOptions field or None where em/gradient/bayes have no such quantity, the smallest value allowed).
ESTIMATOR_SETTINGS = {"pseudo_count": ("pseudo_count", "pseudo_count", "> 0"),
                      "mean_shrinkage": ("mean_strength", "mean_strength", "> 0"),
                      "cov_shrinkage": ("cov_strength", "cov_strength", "> 0"),
                      "cov_floor": ("covariance_floor", None, ">= 0"),
                      "dof_shape": ("dof_shape", "dof_shape", "> 0"),
                      "dof_rate": ("dof_rate", "dof_rate", "> 0")}


def _init_list(text: str):
    """--init's value: one init name, or several comma-separated (a list)."""
    names = [t.strip() for t in text.split(",")]
    bad = [n for n in names if n not in INITS]
    if bad:
        raise argparse.ArgumentTypeError(f"expected each of {list(INITS)}, got {bad} in {text!r}")
    return names[0] if len(names) == 1 else names


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _estimator_settings(args) -> dict:
    """{options field: value} of the estimator-setting flags given, for the method's options (SupervisedOptions
    for supervised, PriorOptions otherwise); QSRKError for a bad value or a flag the method has no use for."""
    import math

    out = {}
    for name, (sup_field, prior_field, bound) in ESTIMATOR_SETTINGS.items():
        value = getattr(args, name)
        if value is None:
            continue
        field = sup_field if args.method == "supervised" else prior_field
        if field is None:
            raise QSRKError(f"fit: {_flag(name)} applies to --method supervised, got --method {args.method} "
                            "(its covariance prior keeps covariances positive definite; see docs/learning.md)")
        if not math.isfinite(value) or (value <= 0 if bound == "> 0" else value < 0):
            raise QSRKError(f"fit: {_flag(name)}: expected a finite number {bound}, got {value}")
        out[field] = value
    return out


def _cmd_fit(args) -> int:
    from .outputs import Output, check_outputs

    check_outputs([Output("--out", args.out, "model")], {"--tracks": args.tracks, "--spec": args.spec})
    if args.by is not None and args.coordinator is not None:
        raise QSRKError("fit: --by fits one model per value in this process; it does not take --coordinator")
    if args.method != "em" and args.coordinator is not None:
        raise QSRKError(f"fit: --coordinator applies to --method em (its E-step is split over the processes), "
                        f"got --method {args.method}")
    # before anything imports JAX's backends: every process of a multi-process run joins first
    joined = join_processes(args.coordinator, args.num_processes, args.process_id)
    if args.seed < 0:
        raise QSRKError(f"fit: --seed: expected an integer >= 0, got {args.seed}")
    for name in BAYES_ONLY if args.method != "bayes" else ():
        if getattr(args, name) is not None:
            raise QSRKError(f"fit: {_flag(name)} applies to --method bayes, got --method {args.method}")
    settings = _estimator_settings(args)
    from .learning import PriorOptions, SupervisedOptions, fit
    from .model_io import save_model
    from .spec import load_spec

    if args.batch_size < 1:  # every method reads a Parquet table in chunks of it
        raise QSRKError(f"fit: --batch-size: expected an integer >= 1, got {args.batch_size}")
    spec = load_spec(args.spec)
    if args.method == "supervised":
        for name in ITERATIVE_ONLY:
            if getattr(args, name) is not None:
                raise QSRKError(f"fit: {_flag(name)} applies to --method em|gradient|bayes")
        kwargs = {"supervised": SupervisedOptions(**settings)}
    else:
        for name in ("max_iters", "restarts", "samples", "warmup"):
            value = getattr(args, name)
            if value is not None and value < (1 if name == "restarts" else 0):
                raise QSRKError(f"fit: {_flag(name)}: expected an integer >= {1 if name == 'restarts' else 0}, "
                                f"got {value}")
        kwargs = {"init": args.init, "restarts": args.restarts or 1,
                  "max_iters": 100 if args.max_iters is None else args.max_iters,
                  "tol": 1e-5 if args.tol is None else args.tol, "seed": args.seed,
                  "progress": not args.no_progress, "batch_size": args.batch_size,
                  "prior": PriorOptions(**settings)}
        if args.method == "gradient":
            kwargs["objective"] = args.objective
        if args.method == "bayes":
            kwargs["bayes_samples"] = 200 if args.samples is None else args.samples
            kwargs["bayes_warmup"] = 200 if args.warmup is None else args.warmup
    if args.by is not None:
        from .model_set import fit_by

        model_set = fit_by(spec, args.tracks, args.by, args.method, source=args.tracks, **kwargs)  # reads the file
        save_model(model_set, args.out)
        fitted = ", ".join(f"{value}: {m.info['sequences']} tracks, {m.info['steps']} steps"
                           for value, m in model_set.models.items())
        print(f"fitted {spec.name} ({spec.num_states} joint states, {args.method}) per {args.by}, "
              f"{model_set.count_text()} ({fitted}) -> {args.out}")
        if len(model_set.models) == 1:
            print(f"note: column {args.by!r} has one value in {args.tracks}: the set holds one model, the same "
                  f"as a fit without --by", file=sys.stderr)
        return 0
    model = fit(spec, args.tracks, source=args.tracks, method=args.method, **kwargs)
    writer = not joined or args.process_id == 0  # every process holds the same parameters; process 0 writes
    if writer:
        save_model(model, args.out)  # atomic: an interrupted fit leaves no model file
    info = model.info
    extra = f", log-posterior {info['final_log_posterior']:.6g}" if "final_log_posterior" in info else ""
    if "num_samples" in info:
        extra += f", {info['num_samples']} NUTS samples after {info['num_warmup']} warm-up steps"
    where = args.out if writer else f"{args.out} (written by process 0)"
    if joined:
        extra += f", process {args.process_id} of {args.num_processes}"
    print(f"fitted {spec.name} ({spec.num_states} joint states, {args.method}) on {info['sequences']} tracks, "
          f"{info['steps']} steps{extra} -> {where}")
    return 0


def _cmd_show(args) -> int:
    from .learning import describe_model
    from .model_io import load_model

    if args.top < 0:
        raise QSRKError(f"show: --top: expected an integer >= 0, got {args.top}")
    print(describe_model(load_model(args.model), top=args.top, all_configurations=args.all))  # a model or a set
    return 0


def _keep_frame(out, tracks):
    """The prediction `out` (one row per row of `tracks`, in its order) with the input's frame column after t,
    when it has one: `qsrk overlay --tracks` places the relations by frame."""
    if "frame" in tracks.columns and "frame" not in out.columns and len(out) == len(tracks):
        out = out.copy()
        out.insert(list(out.columns).index("t") + 1, "frame", tracks["frame"].to_numpy())
    return out


def _cmd_predict(args) -> int:
    from .outputs import Output, check_outputs

    check_outputs([Output("--out", args.out, "table")], {"--model": args.model, "--tracks": args.tracks})
    from .model_io import load_model
    from .pipeline import predict
    from .tracks import read_tracks, write_tracks

    model = load_model(args.model)
    tracks = read_tracks(args.tracks)
    out = _keep_frame(predict(model, tracks, args.command, source=args.tracks), tracks)
    write_tracks(out, args.out)
    print(f"{args.command}: {len(out)} rows -> {args.out}")
    return 0


def _cmd_baseline(args) -> int:
    from .outputs import Output, check_outputs

    check_outputs([Output("--out", args.out, "table")], {"--tracks": args.tracks, "--spec": args.spec})
    from .pipeline import baseline_predict
    from .spec import load_spec
    from .tracks import ROW_COLUMNS, read_tracks_loose, write_tracks

    spec = load_spec(args.spec)
    tracks = read_tracks_loose(args.tracks)
    out = _keep_frame(baseline_predict(spec, tracks, skip_undeclared=args.skip_undeclared, source=args.tracks),
                      tracks)
    write_tracks(out, args.out)  # atomic; the table needs only the key columns and those the rules read
    columns = [c for c in out.columns if c not in (*ROW_COLUMNS, "frame")]
    print(f"baseline {spec.name}: {len(out)} rows, columns {', '.join(columns)} -> {args.out}")
    return 0


def _label_columns(text: str) -> list[str]:
    """The label columns of `evaluate --columns` (comma-separated); QSRKError for none, a repeated one or a row key."""
    from .tracks import ROW_COLUMNS

    columns = [c.strip() for c in text.split(",") if c.strip()]
    if not columns:
        raise QSRKError(f"evaluate: --columns: expected label column names separated by commas, got {text!r}")
    repeated = sorted({c for c in columns if columns.count(c) > 1})
    if repeated:
        raise QSRKError(f"evaluate: --columns: expected each label column once, got {repeated} more than once")
    keys = [c for c in columns if c in ROW_COLUMNS]
    if keys:
        raise QSRKError(f"evaluate: --columns: expected label columns, got the row key column(s) {keys} (rows are "
                        "matched on sequence, t, subject, object)")
    return columns


def _cmd_evaluate(args) -> int:
    from .pipeline import evaluation
    from .tracks import read_tracks_loose

    columns = None if args.columns is None else _label_columns(args.columns)
    result = evaluation(read_tracks_loose(args.pred), read_tracks_loose(args.truth), columns, per=args.per,
                        missing=args.missing)
    coverage = 100.0 * result.total_coverage
    if args.json:
        print(json.dumps({**{k: round(v, 4) for k, v in result.accuracy.items()},
                          "coverage": round(coverage, 4), "per": result.per}))
    else:
        for k, v in result.accuracy.items():
            print(f"{k}: {v:.2f}%")
        groups = max(result.groups.values())
        print(f"coverage: {coverage:.2f}% of {max(result.labelled.values())} labelled truth rows predicted; "
              f"averaged per {result.per.replace('-', ' ')} ({groups} groups)")
    return 0


def _cmd_smooth_rates(args) -> int:
    from .outputs import Output, check_outputs

    # IN, or --tracks as every other command that reads a track table names it
    if (args.tracks is None) == (args.tracks_in is None):
        raise QSRKError("smooth-rates: expected the input table once, as IN or as --tracks, got "
                        + ("neither" if args.tracks is None else f"both ({args.tracks_in!r} and {args.tracks!r})"))
    if args.order is not None and args.method != "savgol":  # average has no degree: it was ignored
        raise QSRKError(f"smooth-rates: --order applies to --method savgol, got --method {args.method}")
    given = "--tracks" if args.tracks is not None else "IN"
    args.tracks = args.tracks if args.tracks is not None else args.tracks_in
    check_outputs([Output("--out", args.out, "table")], {given: args.tracks})
    from .tracks import read_tracks, write_tracks
    from .transforms import smooth_rates

    columns = [c.strip() for item in args.columns for c in item.split(",") if c.strip()]
    order = 2 if args.order is None else args.order
    out = smooth_rates(read_tracks(args.tracks), args.window, args.method, columns, order, source=args.tracks)
    write_tracks(out, args.out)
    print(f"smooth-rates: {', '.join(columns)} ({args.method}, window {args.window}) over {len(out)} rows -> "
          f"{args.out}")
    return 0


def _cmd_sample(args) -> int:
    from .outputs import Output, check_outputs

    check_outputs([Output("--out", args.out, "table"), Output("--save-model", args.save_model, "model")],
                  {"--model": args.model, "--spec": args.spec})
    from .model_io import Model, load_model, save_model
    from .pipeline import sample_tracks
    from .sampling import random_params
    from .spec import load_spec
    from .tracks import write_tracks

    if (args.model is None) == (args.spec is None):
        raise QSRKError("sample: give exactly one of --model MODEL or --spec NAME|FILE")
    if args.seed < 0:
        raise QSRKError(f"sample: --seed: expected an integer >= 0, got {args.seed}")
    if args.model is not None:
        if args.save_model:
            raise QSRKError("sample: --save-model goes with --spec (a model drawn from the seed)")
        model = load_model(args.model)
    else:
        spec = load_spec(args.spec)
        model = Model(spec, random_params(spec, args.seed), {"method": "random_params", "seed": args.seed})
    if args.sequences < 1 or args.steps < 1:
        raise QSRKError(f"sample: --sequences and --steps must be >= 1, got {args.sequences}, {args.steps}")
    df = sample_tracks(model, args.sequences, args.steps, seed=args.seed)
    if args.save_model:
        save_model(model, args.save_model)
    write_tracks(df, args.out)
    from .model_set import ModelSet

    per = f" from each of {model.count_text()} ({model.by} {', '.join(model.models)})" \
        if isinstance(model, ModelSet) else ""
    print(f"sampled {args.sequences} sequences x {args.steps} steps{per} -> {args.out}")
    return 0


def package_version() -> str:
    """The installed package's version (importlib.metadata: no import of the package's heavy modules)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("qsr-kinematics")
    except PackageNotFoundError:
        return "unknown (not installed)"


class _VersionAction(argparse.Action):
    """--version: print `qsrk <version>` on stdout and exit 0 (the version is looked up only when asked)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="print the version and exit"):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"qsrk {package_version()}")
        parser.exit()


class _OneLineParser(argparse.ArgumentParser):
    """argparse whose refusals are one line like every other error of qsrk (docs/cli.md), status 2; the
    usage block is one --help away (its subparsers, plugins' included, are of this class too)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    ap = _OneLineParser(prog="qsrk", description="Probabilistic qualitative spatial relations "
                                 "(RCC, QTC, QDC) from metric tracks with a kinematic DBN.")
    ap.add_argument("--version", action=_VersionAction)
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("fit", help="fit a model spec to a track table (supervised counting, EM, gradient, "
                       "Bayesian)")
    p.add_argument("--spec", required=True, help="qsrnet, qsrnet-calculi, qsrnet-calculi-visibility, independent, or a spec JSON file")
    p.add_argument("--tracks", required=True, help="track table (.csv or .parquet; Parquet streams for em)")
    p.add_argument("--out", required=True, help="model file to write (.npz)")
    p.add_argument("--method", choices=["supervised", "em", "gradient", "bayes"], default="supervised",
                   help="supervised: counting (needs every label column); em: MAP-EM, semi-supervised where "
                   "label columns are present; gradient: optax; bayes: NUTS over the CPTs (small data)")
    p.add_argument("--init", type=_init_list, metavar="INIT[,INIT...]",
                   help="starting point(s), each of thresholds, kmeans, labels, random (thresholds: the spec's "
                   "baseline rules, k-means for variables without one; kmeans: k-means on the metrics of each "
                   "variable's observation groups; labels: the labelled steps alone). Several, comma-separated, "
                   "run one fit each and keep the best. Default: thresholds, and thresholds,labels where the "
                   "table is semi-supervised (every variable labelled somewhere, some step labelled in none)")
    p.add_argument("--restarts", type=int, help="fits from different starts; the best is kept (default 1)")
    p.add_argument("--max-iters", type=int, help="iterations at most (default 100)")
    p.add_argument("--tol", type=float, help="stop when the objective gains less than this per step (1e-5)")
    p.add_argument("--samples", type=int, help="bayes: NUTS samples kept (default 200); --max-iters bounds the "
                   "MAP-EM run that starts the chain")
    p.add_argument("--warmup", type=int, help="bayes: NUTS warm-up steps (default 200)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, default=256, help="sequences per E-step call / streamed chunk")
    p.add_argument("--objective", choices=["generative", "discriminative"], default="generative",
                   help="gradient: log p(m) or log p(labels | m)")
    p.add_argument("--pseudo-count", type=float, help="Dirichlet pseudo-count per CPT entry (all methods; "
                   "default 1)")
    p.add_argument("--mean-shrinkage", type=float, help="pseudo-samples of each configuration's prior mean: the "
                   "additive back-off (supervised, default 1) or the data's mean (em/gradient/bayes, default 0.01)")
    p.add_argument("--cov-shrinkage", type=float, help="pseudo-samples of the prior covariance: the pooled "
                   "within-configuration covariance (supervised, default d + 2) or the inverse-Wishart / "
                   "inverse-gamma prior's extra degrees of freedom (em/gradient/bayes, default 1)")
    p.add_argument("--cov-floor", type=float, help="supervised: added to every variance, as a fraction of the "
                   "metric's squared robust scale (default 1e-4, i.e. 1 %% of its scale as a standard deviation)")
    p.add_argument("--dof-shape", type=float, help="shape of the Gamma prior on Student-t degrees of freedom "
                   "that the spec fits (all methods; default 2)")
    p.add_argument("--dof-rate", type=float, help="rate of that Gamma prior (all methods; default 0.1: mode 10, "
                   "mean 20)")
    p.add_argument("--coordinator", help="HOST:PORT of process 0: join a multi-process JAX run (with "
                   "--num-processes, --process-id; --method em); docs/distributed.md")
    p.add_argument("--num-processes", type=int, help="processes of the multi-process run")
    p.add_argument("--process-id", type=int, help="this process's index, 0 .. --num-processes - 1 (0 writes --out)")
    p.add_argument("--by", metavar="COLUMN", help="one model per value of this column of the table (one value "
                   "per pair, e.g. subject): a model set that filter, smooth, viterbi, show and sample take like a "
                   "model; each pair is predicted by its value's model (docs/learning.md, 'One model per pair class')")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_fit)
    p = sub.add_parser("show", help="a model's spec, sample counts, each observation group's means and standard "
                       "deviations per configuration, and the most likely transitions per variable")
    p.add_argument("model", help="model file (.npz)")
    p.add_argument("--top", type=int, default=5, help="transitions listed per variable, and configurations per "
                   "observation group (those with the most (expected) samples; default 5)")
    p.add_argument("--all", action="store_true", help="list every configuration of each observation group")
    p.set_defaults(func=_cmd_show)
    for name, what in (("filter", "filtered marginals p(z_t | m_1:t) and their MAP labels"),
                       ("smooth", "smoothed marginals p(z_t | m_1:T) and their MAP labels"),
                       ("viterbi", "the joint MAP path (labels)")):
        p = sub.add_parser(name, help=f"per-row {what}")
        p.add_argument("--model", required=True, help="model file (.npz) from `qsrk fit`")
        p.add_argument("--tracks", required=True, help="track table (.csv or .parquet)")
        p.add_argument("--out", required=True, help="output table (.csv or .parquet)")
        p.set_defaults(func=_cmd_predict)
    p = sub.add_parser("baseline", help="per-row labels of the spec's deterministic baselines (its variables' "
                       "baseline rules; no model)")
    p.add_argument("--spec", required=True, help="qsrnet, qsrnet-calculi, qsrnet-calculi-visibility, independent, or a spec JSON file")
    p.add_argument("--tracks", required=True, help="track table (.csv or .parquet) with the columns the rules read")
    p.add_argument("--out", required=True, help="output table (.csv or .parquet), scored by `qsrk evaluate`")
    p.add_argument("--skip-undeclared", action="store_true",
                   help="leave out variables without a baseline (default: refuse, naming them)")
    p.set_defaults(func=_cmd_baseline)
    p = sub.add_parser("evaluate", help="per-calculus accuracy: per pair, then averaged over pairs (percent)")
    p.add_argument("--pred", required=True, help="prediction table (from filter/smooth/viterbi)")
    p.add_argument("--truth", required=True, help="labelled track table")
    p.add_argument("--per", choices=["pair", "sequence-pair"], default="pair",
                   help="groups averaged: pair = a subject-object pair pooled over all sequences (the paper's, "
                   "default); sequence-pair = each pair of each sequence (object names reused across recordings)")
    p.add_argument("--missing", choices=["error", "wrong", "skip"], default="error",
                   help="truth-labelled rows without a prediction: error (default), count as wrong, or skip "
                   "(the coverage line says how much was scored)")
    p.add_argument("--columns", help="label columns to score, comma-separated (default: truth's rcc, qtc, qdc)")
    p.add_argument("--json", action="store_true",
                   help='print {"rcc": .., "qtc": .., "qdc": .., "coverage": .., "per": ..} (percent)')
    p.set_defaults(func=_cmd_evaluate)
    p = sub.add_parser("sample", help="sample labelled sequences from a model or a random model of a spec")
    p.add_argument("--model", help="model file to sample from")
    p.add_argument("--spec", help="qsrnet or a spec JSON of a generative model (each metric scored once: not independent or the calculi presets, docs/spec.md): draw a random sensible model from --seed")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sequences", type=int, required=True)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--out", required=True, help="track table to write (.csv or .parquet)")
    p.add_argument("--save-model", help="with --spec: also write the drawn model (.npz)")
    p.set_defaults(func=_cmd_sample)
    p = sub.add_parser("tracks", help="transforms of a track table (smooth-rates)")
    tsub = p.add_subparsers(dest="transform", required=True, metavar="TRANSFORM")
    p = tsub.add_parser("smooth-rates", help="causally smooth rate columns per track (online-safe)",
                        description="Smooth rate columns along each (sequence, subject, object) track using only "
                                    "past and present steps (docs/tracks.md).")
    p.add_argument("tracks_in", metavar="IN", nargs="?", help="track table (.csv or .parquet)")
    p.add_argument("--tracks", help="the same as IN (the name the other commands give their track table)")
    p.add_argument("--out", required=True, help="output table (.csv or .parquet)")
    p.add_argument("--window", type=int, required=True, help="steps in the causal window (the current one included)")
    p.add_argument("--method", choices=["average", "savgol"], default="average",
                   help="average: mean of the window (default); savgol: least-squares polynomial at the newest step")
    p.add_argument("--order", type=int, help="savgol: polynomial degree, < window (default 2)")
    p.add_argument("--columns", nargs="+", default=["m3,m4,m5"],
                   help="columns to smooth, space- or comma-separated (default m3 m4 m5)")
    p.set_defaults(func=_cmd_smooth_rates)
    for module in command_modules():
        importlib.import_module(module).register(sub)
    return ap


def command_modules() -> list[str]:
    """The modules that register sub-commands: the core's, then the COMMAND_GROUP entry points sorted by name."""
    from importlib.metadata import entry_points

    plugins = sorted(entry_points(group=COMMAND_GROUP), key=lambda e: e.name)
    return [*CORE_COMMAND_MODULES, *(e.value for e in plugins if e.value not in CORE_COMMAND_MODULES)]


@contextlib.contextmanager
def _terminate_as_interrupt():
    """SIGTERM and SIGHUP (kill, `timeout`, a closed terminal) stop the command the way Ctrl-C does, with
    KeyboardInterrupt, so the atomic writers remove their temporary files; the old handlers come back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt(int(signum))

    names = [s for s in ("SIGTERM", "SIGHUP") if hasattr(signal, s)]
    previous = {s: signal.signal(getattr(signal, s), interrupt) for s in names}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(getattr(signal, s), handler)


def main(argv=None) -> int:
    from .compile_cache import enable_for_process

    parser = build_parser()
    args = parser.parse_args(argv)
    enable_for_process()  # JAX commands reuse compiled programs across runs (docs/cli.md); imports no JAX
    with _terminate_as_interrupt():
        return _run(args)


def _run(args) -> int:
    command = " ".join(filter(None, (args.command, getattr(args, "transform", None))))  # "tracks smooth-rates"
    try:
        return int(args.func(args) or 0)
    except QSRKError as exc:
        print(f"qsrk {command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM / SIGHUP (the signal number is the argument)
        signum = exc.args[0] if exc.args and isinstance(exc.args[0], int) else int(signal.SIGINT)
        print(f"qsrk {command}: interrupted", file=sys.stderr)
        return 128 + signum
    except BrokenPipeError:  # e.g. `qsrk qsrlib ... | head`: the reader left; not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
