"""The perception block of docs/api.md from the package's signatures and docstrings.

    python docs/tools/api_perception.py      # print it; `python docs/tools/api_core.py --write` rewrites both blocks
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from api_core import first, names_table, sig  # noqa: E402

import perception as p  # noqa: E402


def perception_block() -> str:
    lines = names_table("Perception (`perception`, docs/perception.md)", p, "{} entries")
    lines += ["", "### `Segmenter` methods", "", "| method | what it does |", "|---|---|"]
    lines += [f"| `{n}{sig(getattr(p.Segmenter, n))}` | {first(getattr(p.Segmenter, n))} |" for n in ("segment", "raw")]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(perception_block(), end="")
