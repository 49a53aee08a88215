"""The code in docs/online.md runs as written (each page's python blocks in order, one namespace)."""

import pathlib
import re

import numpy as np

DOCS = pathlib.Path(__file__).parent.parent / "docs"


def test_online_md_har_loop_runs():
    text = (DOCS / "online.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) == 2
    ns: dict = {}
    for block in blocks:
        exec(compile(block, "docs/online.md", "exec"), ns)  # noqa: S102 - our own documentation
    # the pure loop's last state: pair 0 stepped 10 times, pair 1 from frame 3 on
    np.testing.assert_array_equal(np.asarray(ns["state"].steps), [10, 7])
    assert ns["online"].state.steps.tolist() == [4, 7]  # pair 0 was reset at frame 6
