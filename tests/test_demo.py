import re

from experiments.demo import DEMO_ROWS, main

ROW = re.compile(r"^(?P<name>.+?)\s+(?P<rcc>\d+\.\d\d)%\s+(?P<qtc>\d+\.\d\d)%\s+(?P<qdc>\d+\.\d\d)%$")


def _tables(out: str) -> dict[str, dict[str, tuple[float, float, float]]]:
    """{table title: {row: (rcc, qtc, qdc)}} of the demo's printed tables."""
    tables, title = {}, None
    for line in out.splitlines():
        if line.startswith("Part "):
            title = line
            tables[title] = {}
        elif title and (m := ROW.match(line)):
            tables[title][m["name"].strip()] = tuple(float(m[c]) for c in ("rcc", "qtc", "qdc"))
    return tables


def test_demo_runs_and_its_accuracies_are_sane(tmp_path, capsys):
    assert main(["--train", "20", "--test", "6", "--steps", "30", "--kitchen-videos", "2", "--perceive-videos", "2",
                 "--perceive-folds", "2", "--perceive-duration", "3", "--perceive-width", "320",
                 "--perceive-height", "240", "--out", str(tmp_path), "--no-progress"]) == 0
    tables = _tables(capsys.readouterr().out)
    part1 = next(v for k, v in tables.items() if k.startswith("Part 1"))
    part2b = next(v for k, v in tables.items() if k.startswith("Part 2") and "set B" in k)
    part3 = next(v for k, v in tables.items() if k.startswith("Part 3"))
    assert set(part1) == {"true model", "qsrnet (fitted DBN)", "independent HMMs (fitted)", "thresholds baseline"}
    assert "qsrnet (fitted DBN)" in part2b and list(part3) == list(DEMO_ROWS)
    for table in tables.values():
        for accs in table.values():
            assert all(0 <= a <= 100 for a in accs)
    # sane, not only printed: the true model of part 1 is far above chance (27 QTC labels) and the fitted DBN
    # close to it; on exact metrics the thresholds define QTC / QDC, so they are exact
    assert part1["true model"][1] > 50 and part1["qsrnet (fitted DBN)"][0] > part1["true model"][0] - 25
    assert part2b["thresholds baseline"][1:] == (100.0, 100.0)
    assert part3["Thresholds"] != part3["QSRNet"] and part3["Hold last"][0] >= part3["Thresholds"][0]
    assert (tmp_path / "table2" / "table.md").is_file() and (tmp_path / "table2" / "marginals.png").is_file()
    assert (tmp_path / "qsrnet.npz").exists() and (tmp_path / "test.csv").exists()
