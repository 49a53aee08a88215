from experiments.demo import main


def test_demo_smoke(tmp_path, capsys):
    assert main(["--train", "20", "--test", "6", "--steps", "30", "--kitchen-videos", "2",
                 "--perceive-videos", "2", "--perceive-duration", "1.5", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for row in ("true model", "qsrnet (fitted DBN)", "independent HMMs (fitted)", "thresholds baseline"):
        assert row in out
    assert "Part 2: SimKitchen exact metrics, set B" in out
    assert "Part 3: perceived metrics (ONNX segmenter + point clouds), held-out set A" in out
    assert (tmp_path / "perceived_B.parquet").exists()
    assert (tmp_path / "qsrnet.npz").exists() and (tmp_path / "test.csv").exists()
