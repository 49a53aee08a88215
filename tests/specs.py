"""Small random specs for brute-force comparisons."""

from qsr_kinematics.spec import ModelSpec, ObservationGroup, StateZero, TransitionZero, Variable


def small_dbn(covariance="full", initial="joint", zeros=False):
    """R(3) | R, Q;  Q(3) | Q;  D(2) | D, Q; two groups: (m1, m2) | R, D and (m3,) | Q."""
    return ModelSpec(
        "small",
        (Variable("R", ("DC", "PO", "PP"), ("R", "Q"), "rcc"),
         Variable("Q", ("-", "0", "+"), ("Q",), "qtc"),
         Variable("D", ("near", "far"), ("D", "Q"), "qdc")),
        (ObservationGroup("a", ("m1", "m2"), ("R", "D"), covariance),
         ObservationGroup("b", ("m3",), ("Q",), "diag")),
        initial=initial,
        transition_zeros=(TransitionZero("R", "PP", {"R": "DC"}),) if zeros else (),
        state_zeros=(StateZero({"R": "PP", "D": "far"}),) if zeros else (),
    )


def three_parents():
    """A custom calculus with a parentless variable and a group over an extra metric column."""
    return ModelSpec(
        "custom",
        (Variable("A", ("x", "y"), ("A", "B"), "a"),
         Variable("B", ("u", "v", "w"), ("B",), "b"),
         Variable("C", ("p", "q"), (), "c")),
        (ObservationGroup("g1", ("m1", "contain"), ("A", "C"), "tied"),
         ObservationGroup("g2", ("m2", "m3", "m4"), ("B",), "spherical")),
        initial="independent",
    )


ALL_SMALL = [
    small_dbn("full"), small_dbn("diag"), small_dbn("tied"), small_dbn("spherical"),
    small_dbn("full", "independent"), small_dbn("full", zeros=True), three_parents(),
]


def kinds_dbn(covariance="full", dof=None, fit_boundaries=False, outliers=False):
    """small_dbn's structure with one group of every non-Gaussian kind: a Student-t over (m1, m2) | R, D, a
    2-component mixture over m4 | Q, noisy thresholds of m3 | Q and of m5 | D (with outliers: m5's noise
    a two-scale mixture)."""
    from qsr_kinematics.spec import threshold_group

    variables = (Variable("R", ("DC", "PO", "PP"), ("R", "Q"), "rcc"),
                 Variable("Q", ("-", "0", "+"), ("Q",), "qtc"),
                 Variable("D", ("near", "far"), ("D", "Q"), "qdc"))
    return ModelSpec(
        "kinds",
        variables,
        (ObservationGroup("contact", ("m1", "m2"), ("R", "D"), covariance, "student_t", dof=dof),
         ObservationGroup("rate", ("m4",), ("Q",), "diag" if covariance == "full" else covariance, "mixture",
                          components=2),
         threshold_group(variables[1], "m3", (-0.05, 0.05), fit_boundaries=fit_boundaries),
         threshold_group(variables[2], "m5", (1.0,), outliers=outliers)),
    )


KIND_SPECS = [kinds_dbn("full"), kinds_dbn("diag", dof=4.0), kinds_dbn("spherical", fit_boundaries=True, outliers=True)]


def scaling_benchmark():
    """benchmarks/scaling.py as a module, loaded from its file: putting benchmarks/ on sys.path would shadow
    the perception package by benchmarks/perception.py for every test after it."""
    import importlib.util
    import sys
    from pathlib import Path

    if "scaling_benchmark" not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            "scaling_benchmark", Path(__file__).resolve().parents[1] / "benchmarks" / "scaling.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        sys.modules["scaling_benchmark"] = module
    return sys.modules["scaling_benchmark"]
