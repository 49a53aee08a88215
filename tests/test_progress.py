"""Progress bars of the long steps (stderr, tqdm): rendering with worker processes counts frame by frame."""

import pandas as pd

from experiments.simkitchen.dataset import generate_dataset


def test_parallel_rendering_reports_every_frame_and_matches_one_worker(tmp_path, capsys):
    kw = dict(videos=2, seed=3, object_set="A", fps=4.0, width=64, height=48, duration=1.5)
    two = generate_dataset(tmp_path / "two", workers=2, progress=True, **kw)
    err = capsys.readouterr().err
    assert "simkitchen A: 100%" in err and f"{two['frames']}/{two['frames']}" in err
    one = generate_dataset(tmp_path / "one", workers=1, progress=False, **kw)
    assert capsys.readouterr().err == ""
    pd.testing.assert_frame_equal(pd.read_parquet(two["tracks"]), pd.read_parquet(one["tracks"]))
