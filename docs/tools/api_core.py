"""Print the core API table of docs/api.md from the package's signatures and docstrings.

    python docs/tools/api_core.py > /tmp/core.md
"""

import inspect

import qsr_kinematics as q
from qsr_kinematics import calculi, emissions, factored, params, tracks


def sig(o):
    try:
        return str(inspect.signature(o)).replace("|", "\\|").replace("ForwardRef(", "(")
    except (TypeError, ValueError):
        return ""


def first(o):
    return (inspect.getdoc(o) or "").split("\n")[0].replace("|", "/")


def names_table(title, module, constant="the {} labels"):
    """A markdown table of a module's public names (__all__): signature and first docstring line."""
    print(f"## {title}\n\n| name | signature | what it does |\n|---|---|---|")
    for n in module.__all__:
        o = getattr(module, n)
        if inspect.isclass(o) or inspect.isfunction(o):
            print(f"| `{n}` | `{n}{sig(o)}` | {first(o)} |")
        else:
            print(f"| `{n}` | constant | {constant.format(len(o))} |")


def main():
    names_table("Core (`qsr_kinematics`)", q)
    for cls, names in ((q.Engine, ["log_likelihood", "filter", "filter_joint", "smooth", "smooth_joint", "viterbi",
                                   "emission_log_likelihoods", "variable_marginals", "unravel", "initial_joint",
                                   "prepare", "prepare_labels", "to_carry", "from_carry"]),
                       (q.OnlineFilter, ["step", "reset"])):
        print(f"\n### `{cls.__name__}` methods\n\n| method | what it does |\n|---|---|")
        for n in names:
            print(f"| `{n}{sig(getattr(cls, n))}` | {first(getattr(cls, n))} |")
    print("\n### Building blocks\n\n| name | signature | what it does |\n|---|---|---|")
    for mod, names in ((factored, ["make_plan", "make_schedule", "best_carry", "stage_factors", "sum_product",
                                   "max_product"]),
                       (emissions, ["features", "pattern_coefficients", "group_coefficients", "loglik_selected",
                                    "loglik_gathered", "group_loglik", "present_patterns"]),
                       (params, ["full_covariance", "transition_zero_masks", "state_zero_mask", "validate_params"]),
                       (calculi, ["centre_rates", "qtc_from_rates", "qdc_from_distance", "rcc_from_metrics",
                                  "rcc_from_centre_distance", "dead_zone_from_rates"]),
                       (tracks, ["TrackBatch", "KEY_COLUMNS"])):
        for n in names:
            o = getattr(mod, n)
            short = mod.__name__.split(".")[-1]
            if inspect.isclass(o) or inspect.isfunction(o):
                print(f"| `{short}.{n}` | `{n}{sig(o)}` | {first(o)} |")
            else:
                print(f"| `{short}.{n}` | constant | {o} |")


if __name__ == "__main__":
    main()
