"""Print the perception API table of docs/api.md from the package's signatures and docstrings.

    python docs/tools/api_perception.py > /tmp/perception.md
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from api_core import first, names_table, sig  # noqa: E402

import perception as p  # noqa: E402


def main():
    names_table("Perception (`perception`, docs/perception.md)", p, "{} entries")
    print("\n### `Segmenter` methods\n\n| method | what it does |\n|---|---|")
    for n in ("segment", "raw"):
        print(f"| `{n}{sig(getattr(p.Segmenter, n))}` | {first(getattr(p.Segmenter, n))} |")


if __name__ == "__main__":
    main()
