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
