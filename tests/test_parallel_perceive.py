"""Per-video perception in several processes and on Dask gives exactly the serial table (perception/parallel.py)."""

from __future__ import annotations

import pickle
import shutil
import sys

import cv2
import numpy as np
import pandas as pd
import pytest

from perception.pairs import pair_set
from perception.parallel import map_videos
from perception.perceive import perceive
from perception.segmenter import load_default
from qsr_kinematics.cli import main
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.tracks import read_tracks, write_tracks


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    """Two tiny SimKitchen videos (12 frames of 320 x 240 each)."""
    from experiments.simkitchen.dataset import generate_dataset

    out = tmp_path_factory.mktemp("sk")
    summary = generate_dataset(out, videos=2, seed=3, fps=2.0, duration=6.0, width=320, height=240,
                               progress=False, workers=1)
    return [out / n for n in summary["names"]]


@pytest.fixture(scope="module")
def dask_client():
    """An in-process Dask cluster (threads, no worker processes to start: fast)."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        yield client


@pytest.fixture(scope="module")
def serial(videos):
    """The serial table of the two videos from their masks/ folders (no segmenter: the tests stay fast; the
    segmenter's trip to the workers is test_a_segmenter_is_loaded_once_per_process)."""
    return perceive(videos, pair_set(), None, progress=False)


def _divide_by_zero(video):
    return 1 / 0


def test_jobs_2_from_the_cli_gives_the_serial_table(videos, serial, tmp_path, capsys):
    out = tmp_path / "t.parquet"
    argv = ["perceive", *map(str, videos), "--masks", "--jobs", "2", "--no-progress", "--out", str(out)]
    assert main(argv) == 0
    assert '"jobs": 2' in capsys.readouterr().out
    written = tmp_path / "serial.parquet"  # the serial table through the same writer and reader
    write_tracks(serial, written)
    pd.testing.assert_frame_equal(read_tracks(out), read_tracks(written), check_exact=True)


def test_dask_gives_the_serial_table(videos, serial, dask_client):
    on_dask = perceive(videos, pair_set(), None, progress=False, scheduler=dask_client)
    pd.testing.assert_frame_equal(on_dask, serial, check_exact=True)


def test_a_failing_video_names_itself(videos, tmp_path, dask_client):
    bad = tmp_path / "broken_video"
    shutil.copytree(videos[1], bad)
    frame = sorted((bad / "depth").iterdir())[3]
    cv2.imwrite(str(frame), np.zeros((10, 10), np.uint16))  # a depth frame of the wrong size
    with pytest.raises(QSRKError, match=rf"{bad}.*is 10 x 10 \(in a worker process\)"):
        perceive([videos[0], bad], pair_set(), None, progress=False, jobs=2)
    with pytest.raises(QSRKError, match=r"video b: ZeroDivisionError: division by zero \(on a Dask worker\)"):
        map_videos(_divide_by_zero, ["b"], scheduler=dask_client, progress=False)


def test_results_keep_the_videos_order(dask_client):
    assert map_videos(str.upper, ["a", "b", "c"], progress=False) == ["A", "B", "C"]
    assert map_videos(str.upper, ["a", "b", "c"], scheduler=dask_client, progress=False) == ["A", "B", "C"]


def test_a_segmenter_is_loaded_once_per_process():
    seg = load_default(threads=1)
    first, second = pickle.loads(pickle.dumps(seg)), pickle.loads(pickle.dumps(seg))
    assert first is second and first.card == seg.card and first.model_path == seg.model_path


def test_scheduler_without_dask_says_how_to_install_it(videos, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # `import distributed` now raises ImportError
    out = tmp_path / "t.parquet"
    code = main(["perceive", str(videos[0]), "--masks", "--scheduler", "local", "--no-progress", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and not out.exists()
    assert err[0] == ("qsrk perceive: error: --scheduler: Dask distributed is not installed; "
                      "pip install qsr-kinematics[dask]")


def test_bad_jobs_and_scheduler_are_refused_before_any_work(videos, tmp_path, capsys):
    out = tmp_path / "t.parquet"
    for argv, message in ((["--jobs", "0"], "--jobs: expected an integer >= 1, got 0"),
                          (["--scheduler", "nowhere"], "--scheduler: expected 'local', a scheduler address"),
                          (["--scheduler", "tcp://127.0.0.1:1", "--jobs", "2"], "--jobs: expected 1 with the "
                                                                                 "scheduler tcp://127.0.0.1:1")):
        assert main(["perceive", str(videos[0]), "--masks", "--no-progress", "--out", str(out), *argv]) == 2
        assert message in capsys.readouterr().err and not out.exists()


def test_a_scheduler_that_does_not_answer_is_named(monkeypatch):
    import socket

    import perception.parallel as parallel

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(parallel, "CONNECT_SECONDS", 1)
    with pytest.raises(QSRKError, match=rf"scheduler: cannot connect to the Dask scheduler at tcp://127.0.0.1:{port}"):
        map_videos(str.upper, ["a"], scheduler=f"tcp://127.0.0.1:{port}", progress=False)
