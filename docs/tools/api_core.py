"""The generated blocks of docs/api.md: the core API table (here) and the perception table (api_perception.py).

    python docs/tools/api_core.py --write    # regenerate both blocks of docs/api.md in place
    python docs/tools/api_core.py            # print the core block

Each block lies between `<!-- begin generated: NAME -->` and `<!-- end generated: NAME -->` lines; the rest of
docs/api.md is written by hand. The output depends only on the code (signatures, first docstring lines, in a
fixed order), and tests/test_docs.py checks that regenerating leaves docs/api.md unchanged.
"""

import inspect
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import qsr_kinematics as q  # noqa: E402
from qsr_kinematics import calculi, inference, learning, params, tracks  # noqa: E402
from qsr_kinematics.inference import emissions, factored  # noqa: E402

API_MD = Path(__file__).resolve().parents[1] / "api.md"


def sig(o):
    try:
        return str(inspect.signature(o)).replace("|", "\\|").replace("ForwardRef(", "(")
    except (TypeError, ValueError):
        return ""


def first(o):
    return (inspect.getdoc(o) or "").split("\n")[0].replace("|", "/")


def names_table(title, module, constant="the {} labels") -> list[str]:
    """A markdown table of a module's public names (__all__): signature and first docstring line."""
    lines = [f"## {title}", "", "| name | signature | what it does |", "|---|---|---|"]
    for n in module.__all__:
        o = getattr(module, n)
        if inspect.isclass(o) or inspect.isfunction(o):
            lines.append(f"| `{n}` | `{n}{sig(o)}` | {first(o)} |")
        else:
            lines.append(f"| `{n}` | constant | {constant.format(len(o))} |")
    return lines


def core_block() -> str:
    lines = names_table("Core (`qsr_kinematics`)", q)
    lines += [""] + names_table("Inference, pure functions (`qsr_kinematics.inference`)", inference)
    lines += [""] + names_table("Learning (`qsr_kinematics.learning`)", learning)
    for cls, names in ((q.Engine, ["log_likelihood", "filter", "filter_joint", "smooth", "smooth_joint", "viterbi",
                                   "emission_log_likelihoods", "variable_marginals", "unravel", "initial_joint",
                                   "tables", "to_carry", "from_carry"]),
                       (q.OnlineFilter, ["step", "reset"])):
        lines += ["", f"### `{cls.__name__}` methods", "", "| method | what it does |", "|---|---|"]
        lines += [f"| `{n}{sig(getattr(cls, n))}` | {first(getattr(cls, n))} |" for n in names]
    lines += ["", "### Building blocks", "", "| name | signature | what it does |", "|---|---|---|"]
    for mod, names in ((factored, ["make_plan", "elimination_order", "make_schedule", "best_carry", "stage_factors", "sum_product",
                                   "log_sum_product", "max_product"]),
                       (emissions, ["features", "pattern_table", "loglik_any_pattern", "present_patterns"]),
                       (params, ["full_covariance", "transition_zero_masks", "state_zero_mask", "initial_zero_masks",
                                 "validate_params"]),
                       (calculi, ["centre_rates", "qtc_from_rates", "qdc_from_distance", "rcc_from_metrics",
                                  "rcc_from_centre_distance", "dead_zone_from_rates"]),
                       (tracks, ["TrackBatch", "KEY_COLUMNS"])):
        short = mod.__name__.split(".")[-1]
        for n in names:
            o = getattr(mod, n)
            if inspect.isclass(o) or inspect.isfunction(o):
                lines.append(f"| `{short}.{n}` | `{n}{sig(o)}` | {first(o)} |")
            else:
                lines.append(f"| `{short}.{n}` | constant | {o} |")
    return "\n".join(lines) + "\n"


def splice(text: str, name: str, block: str) -> str:
    """text with the lines between the begin and end markers of block `name` replaced by `block`."""
    begin, end = f"<!-- begin generated: {name} -->\n", f"<!-- end generated: {name} -->\n"
    if text.count(begin) != 1 or text.count(end) != 1 or text.index(begin) > text.index(end):
        raise SystemExit(f"{API_MD}: expected one {begin.strip()!r} line before one {end.strip()!r} line")
    head, rest = text.split(begin)
    return head + begin + block + end + rest.split(end, 1)[1]


def regenerated(text: str) -> str:
    """docs/api.md's text with every generated block regenerated from the code."""
    from api_perception import perception_block

    return splice(splice(text, "core", core_block()), "perception", perception_block())


def main(argv=None):
    args = sys.argv[1:] if argv is None else argv
    if args == ["--write"]:
        API_MD.write_text(regenerated(API_MD.read_text()))
    elif not args:
        print(core_block(), end="")
    else:
        raise SystemExit("usage: python docs/tools/api_core.py [--write]")


if __name__ == "__main__":
    main()
