"""Perception: camera, clouds, metrics, tracking, pairs and the perceive pipeline, against references."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pandas as pd
import pytest

from perception.camera import CameraModel, camera_from_dict
from perception.clouds import CloudOptions, erode_mask, knn_inliers, object_cloud, voxel_downsample
from perception.decoders import Detection
from perception.metrics import CloudIndex, RateOptions, brute_min_distance, pair_rates, savgol_velocity
from perception.pairs import PAPER_PAIRS, load_pairs, pair_set
from perception.perceive import PerceptionOptions, perceive, perceive_video
from perception.tracking import Tracker
from perception.video import VideoFolder
from qsr_kinematics.calculi import centre_rates
from qsr_kinematics.errors import QSRKError

CAM = CameraModel(fx=200.0, fy=210.0, cx=40.5, cy=30.0, width=80, height=60)


def test_back_projection_is_eq5_and_inverts_projection():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 3.0, (60, 80)).astype(np.float32)
    depth[5, 7] = 0.0  # no reading: skipped
    mask = np.zeros((60, 80), bool)
    mask[3:9, 4:12] = True
    R = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.5, -1.0, 2.0]
    cam = CameraModel(CAM.fx, CAM.fy, CAM.cx, CAM.cy, camera_to_world=T)
    pts_cam = cam.back_project(mask, depth, world=False)
    v, u = np.nonzero(mask & (depth > 0))
    d = depth[v, u]
    expected = np.stack([(u - CAM.cx) * d / CAM.fx, (v - CAM.cy) * d / CAM.fy, d], 1)
    np.testing.assert_allclose(pts_cam, expected, rtol=1e-6)
    assert len(pts_cam) == mask.sum() - 1
    uv = cam.project(cam.back_project(mask, depth))
    np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-6)


def test_camera_json_errors_name_the_field():
    with pytest.raises(QSRKError, match="cam.json: fx"):
        camera_from_dict({"fy": 1, "cx": 0, "cy": 0}, source="cam.json")
    with pytest.raises(QSRKError, match="camera_to_world"):
        camera_from_dict({"fx": 1, "fy": 1, "cx": 0, "cy": 0, "camera_to_world": np.ones((4, 4)).tolist()})
    K = [[300, 0, 10], [0, 310, 20], [0, 0, 1]]
    c = camera_from_dict({"K": K, "depth_scale": 4000})
    assert (c.fx, c.fy, c.cx, c.cy, c.depth_scale) == (300, 310, 10, 20, 4000)


@pytest.mark.parametrize("seed", range(6))
def test_min_distance_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    clouds = {}
    for name in "abcd":
        n = int(rng.integers(1, 400))
        centre = rng.normal(0, 0.3 if seed % 2 else 2.0, 3)    # odd seeds: overlapping clouds
        clouds[name] = centre + rng.normal(0, rng.uniform(0.05, 0.5), (n, 3))
    index = CloudIndex(clouds)
    for a in "abcd":
        for b in "abcd":
            if a != b:
                assert index.min_distance(a, b) == pytest.approx(brute_min_distance(clouds[a], clouds[b]), abs=1e-12)
    assert np.isnan(CloudIndex({"a": clouds["a"], "e": np.zeros((0, 3))}).min_distance("a", "e"))
    assert np.isnan(index.min_distance("a", "missing"))


def test_centre_rates_window_is_the_backward_difference_over_w_steps():
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.03, 0.1, 40))
    c1, c2 = rng.normal(size=(40, 3)), rng.normal(size=(40, 3))
    w = 3
    out = centre_rates(t, c1, c2, window=w)
    assert np.all(np.isnan(out[:w, 1:]))
    k = 17
    d = lambda a, b: np.linalg.norm(a - b)  # noqa: E731
    dt = t[k] - t[k - w]
    assert out[k, 1] == pytest.approx((d(c1[k], c2[k]) - d(c1[k - w], c2[k - w])) / dt)
    assert out[k, 2] == pytest.approx((d(c1[k - w], c2[k]) - d(c1[k - w], c2[k - w])) / dt)
    assert out[k, 3] == pytest.approx((d(c1[k], c2[k - w]) - d(c1[k - w], c2[k - w])) / dt)
    # perception's default rates (RateOptions()) are the paper's consecutive-frame differences, by hand:
    # m3 = (|c1 - c2|(k) - |c1 - c2|(k-1)) / dt, m4 with c1 held at k-1, m5 with c2 held at k-1
    rates, dt = pair_rates(t, c1, c2), t[k] - t[k - 1]
    assert np.isnan(rates[0, 1:]).all() and rates[k, 0] == pytest.approx(d(c1[k], c2[k]))
    assert rates[k, 1] == pytest.approx((d(c1[k], c2[k]) - d(c1[k - 1], c2[k - 1])) / dt)
    assert rates[k, 2] == pytest.approx((d(c1[k - 1], c2[k]) - d(c1[k - 1], c2[k - 1])) / dt)
    assert rates[k, 3] == pytest.approx((d(c1[k], c2[k - 1]) - d(c1[k - 1], c2[k - 1])) / dt)


def test_savgol_velocity_is_exact_for_polynomials_and_causal():
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.02, 0.08, 60))      # irregular frame times
    a, b, c = rng.normal(size=(3, 3))
    pos = a + b * t[:, None] + c * t[:, None] ** 2
    vel = savgol_velocity(t, pos, window=5, order=2)
    assert np.all(np.isnan(vel[:4]))
    np.testing.assert_allclose(vel[4:], b + 2 * c * t[4:, None], rtol=1e-6, atol=1e-8)
    # causal: the rate at step k does not depend on later frames
    np.testing.assert_allclose(savgol_velocity(t[:30], pos[:30], 5, 2), vel[:30], rtol=1e-12)
    # a NaN frame spoils exactly the windows that contain it
    pos2 = pos.copy()
    pos2[20] = np.nan
    v2 = savgol_velocity(t, pos2, 5, 2)
    assert np.all(np.isnan(v2[20:25])) and np.all(np.isfinite(v2[25:])) and np.all(np.isfinite(v2[4:20]))


def test_savgol_rates_are_the_distance_derivatives():
    t = np.linspace(0, 2, 41)
    c1 = np.stack([0.3 * t, 0 * t, 0 * t], 1)                   # moving right
    c2 = np.stack([2.0 + 0 * t, 1.0 - 0.2 * t, 0.5 + 0 * t], 1)
    rates = pair_rates(t, c1, c2, RateOptions("savgol", 4, 1))
    k = 20
    u = (c2[k] - c1[k]) / np.linalg.norm(c2[k] - c1[k])
    v1, v2 = np.array([0.3, 0, 0]), np.array([0, -0.2, 0])
    assert rates[k, 2] == pytest.approx(v2 @ u)                 # m4: c1 held
    assert rates[k, 3] == pytest.approx(-v1 @ u)                # m5: c2 held
    h = 1e-6                                                    # m3 = d/dt |c2 - c1|
    dist = lambda s: np.linalg.norm((c2[k] + v2 * s) - (c1[k] + v1 * s))  # noqa: E731
    assert rates[k, 1] == pytest.approx((dist(h) - dist(-h)) / (2 * h), rel=1e-6)


def test_grid_outliers_drop_flying_pixels_and_keep_the_surface():
    depth = np.full((60, 80), 2.0, np.float32)
    mask = np.zeros((60, 80), bool)
    mask[10:50, 10:70] = True
    depth[30, 40] = 3.5                                          # a flying pixel behind the surface
    opt = CloudOptions(erode_px=0)
    pts = object_cloud(CAM, mask, depth, opt)
    assert len(pts) == mask.sum() - 1 and np.all(np.abs(pts[:, 2] - 2.0) < 1e-6)
    none = object_cloud(CAM, mask, depth, opt._replace(outliers="none"))
    assert len(none) == mask.sum()
    knn = object_cloud(CAM, mask, depth, opt._replace(outliers="knn"))
    assert len(knn) <= mask.sum() - 1 and np.all(np.abs(knn[:, 2] - 2.0) < 1e-6)


def test_knn_inliers_and_voxels():
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.normal(0, 0.01, (500, 3)), [[1.0, 1.0, 1.0]]])
    keep = knn_inliers(pts, 8, 2.0)
    assert not keep[-1] and keep[:-1].mean() > 0.9
    grid = np.array([[0.01, 0.01, 0.01], [0.02, 0.03, 0.04], [0.11, 0.0, 0.0]])
    vox = voxel_downsample(grid, 0.1)
    np.testing.assert_allclose(sorted(map(tuple, vox)), sorted([(0.015, 0.02, 0.025), (0.11, 0, 0)]))


def test_erosion_keeps_small_masks():
    big = np.zeros((40, 40), bool)
    big[5:35, 5:35] = True
    assert erode_mask(big, 1).sum() == 28 * 28
    tiny = np.zeros((40, 40), bool)
    tiny[10:12, 10:12] = True
    assert erode_mask(tiny, 1).sum() == 4    # eroding would remove it: kept as is


def _blob(x, y, r=4, shape=(60, 80)):
    m = np.zeros(shape, np.uint8)
    cv2.circle(m, (int(x), int(y)), r, 1, -1)
    return m.astype(bool)


def test_tracker_keeps_identities_through_misses_and_fragments():
    rng = np.random.default_rng(4)
    tracker = Tracker({"cup_left": "cup", "cup_right": "cup", "hand": "hand"})
    for k in range(12):
        left, right = _blob(10 + 2 * k, 20), _blob(60 - 2 * k, 40)   # they pass each other (different rows)
        dets = [Detection("cup", 0.9, left, None), Detection("cup", 0.8, right, None)]
        if k == 5:
            dets = dets[1:]                                           # the left cup missed once
        if k == 7:                                                    # the hand split in two by an occlusion
            hand = _blob(40, 10, 6)
            top, bottom = hand.copy(), hand.copy()
            top[10:, :], bottom[:11, :] = False, False
            dets += [Detection("hand", 0.7, top, None), Detection("hand", 0.6, bottom, None)]
        dets += [Detection("bottle", 0.9, _blob(5, 5), None)]     # not declared: ignored
        order = rng.permutation(len(dets))
        out = tracker.update([dets[i] for i in order])
        if k == 5:
            assert out["cup_left"] is None
        else:
            assert (out["cup_left"] & left).sum() == left.sum() and not (out["cup_left"] & right).any()
        assert (out["cup_right"] & right).sum() == right.sum() and not (out["cup_right"] & left).any()
        if k == 7:
            assert out["hand"].sum() == hand[:10].sum() + hand[11:].sum()
        else:
            assert out["hand"] is None
    assert set(out) == {"cup_left", "cup_right", "hand"}


def test_pairs_files(tmp_path):
    p = tmp_path / "pairs.yaml"
    p.write_text("objects:\n  hand: hand\n  cup_a: cup\npairs:\n  - [hand, cup_a]\n")
    ps = load_pairs(p, classes=["hand", "cup"])
    assert ps.pairs == (("hand", "cup_a"),) and ps.objects == {"hand": "hand", "cup_a": "cup"}
    j = tmp_path / "pairs.json"
    j.write_text(json.dumps({"pairs": [["hand", "teapot"]]}))
    with pytest.raises(QSRKError, match=r"pairs.json: unknown object class\(es\) \['teapot'\]"):
        load_pairs(j, classes=["hand", "cup"])
    p.write_text("objects:\n  hand: hand\npairs:\n  - [hand, cup_b]\n")
    with pytest.raises(QSRKError, match=r"pairs.yaml: pairs name unknown object\(s\) \['cup_b'\]"):
        load_pairs(p)
    with pytest.raises(QSRKError, match="not found"):
        load_pairs(tmp_path / "nope.json")
    assert len(pair_set().pairs) == 20 and pair_set().pairs == PAPER_PAIRS


@pytest.fixture(scope="module")
def tiny_video(tmp_path_factory):
    from experiments.simkitchen.dataset import generate_dataset

    out = tmp_path_factory.mktemp("sk")
    summary = generate_dataset(out, videos=1, seed=3, fps=2.0, duration=6.0, width=320, height=240,
                               progress=False, workers=1)
    return out / summary["names"][0]


def test_perceive_with_true_masks_is_close_to_the_exact_metrics(tiny_video):
    df = perceive_video(tiny_video, pair_set())
    gt = pd.read_parquet(tiny_video / "tracks.parquet")
    assert list(df.columns[:10]) == ["sequence", "frame", "t", "subject", "object", "m1", "m2", "m3", "m4", "m5"]
    assert len(df) == len(gt) and (df[["rcc", "qtc", "qdc"]].values == gt[["rcc", "qtc", "qdc"]].values).all()
    m = df.merge(gt, on=["frame", "subject", "object"], suffixes=("", "_gt"))
    seen = m["m1"].notna()
    assert seen.mean() > 0.4
    assert (m["m1"] - m["m1_gt"]).abs()[seen].median() < 0.03
    assert (m["m2"] - m["m2_gt"]).abs()[seen].median() < 0.06
    # an object with no visible pixels in a frame gives NaN metrics for its pairs, nothing else
    poses = pd.read_parquet(tiny_video / "poses.parquet")
    hidden = poses.loc[poses["pixels"] == 0, ["frame", "name"]]
    for frame, name in hidden.itertuples(index=False):
        rows = m[(m["frame"] == frame) & ((m["subject"] == name) | (m["object"] == name))]
        assert rows["m1"].isna().all()


def test_multi_camera_stitching_of_identical_views_changes_nothing(tiny_video, tmp_path):
    multi = tmp_path / tiny_video.name
    for cam in ("cam0", "cam1"):
        shutil.copytree(tiny_video, multi / cam, ignore=shutil.ignore_patterns("*.parquet"))
    shutil.copy(tiny_video / "tracks.parquet", multi / "tracks.parquet")
    one = perceive_video(tiny_video, pair_set())
    two = perceive([multi], pair_set(), progress=False)
    # duplicated points leave min distances and centroids unchanged
    np.testing.assert_allclose(two[["m1", "m2", "m3", "m4", "m5"]].to_numpy(),
                               one[["m1", "m2", "m3", "m4", "m5"]].to_numpy(), rtol=1e-9, atol=1e-12)


def test_savgol_option_runs_end_to_end(tiny_video):
    opts = PerceptionOptions(rates=RateOptions("savgol", 3, 1))
    df = perceive_video(tiny_video, pair_set(), options=opts)
    first = df[df["frame"] < 2]
    assert first[["m3", "m4", "m5"]].isna().all().all() and df["m3"].notna().any()


def test_bad_video_folders_name_the_file(tiny_video, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(tiny_video, bad)
    first = sorted((bad / "depth").iterdir())[0]
    cv2.imwrite(str(first), np.zeros((10, 10), np.uint16))
    with pytest.raises(QSRKError, match=rf"{first.name}: depth is 10 x 10 but .*rgb.*is 320 x 240"):
        VideoFolder(bad).frame(0)
    first.write_bytes(b"not a png")
    with pytest.raises(QSRKError, match=rf"{first.name}: cannot read the image"):
        VideoFolder(bad).depth_m(0)
    first.unlink()
    with pytest.raises(QSRKError, match=rf"{first.name}: depth frame missing for .*rgb/{first.name}"):
        VideoFolder(bad)
    (tmp_path / "empty").mkdir()
    with pytest.raises(QSRKError, match="empty: not a video folder"):
        perceive([tmp_path / "empty"], pair_set(), progress=False)


def test_cli_perceive_and_overlay(tiny_video, tmp_path, capsys):
    from PIL import Image

    from qsr_kinematics.cli import main
    from qsr_kinematics.tracks import read_tracks, validate_tracks

    out = tmp_path / "tracks.parquet"
    assert main(["perceive", str(tiny_video), "--masks", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out)
    df = read_tracks(out)
    validate_tracks(df)
    assert summary["rows"] == len(df) == 12 * 20 and summary["frames"] == 12
    gif = tmp_path / "o.gif"
    assert main(["overlay", str(tiny_video), "--masks", "--tracks", str(out), "--out", str(gif), "--every", "3"]) == 0
    with Image.open(gif) as im:
        assert im.n_frames == 4 and im.size[0] == 320 and im.size[1] > 240   # the panel below the image
    assert json.loads(capsys.readouterr().out)["frames"] == 4
    assert main(["overlay", str(tiny_video), "--masks", "--out", str(gif), "--show", "hand:teapot"]) == 2
    assert "not among the pairs" in capsys.readouterr().err
    assert main(["overlay", str(tiny_video), "--masks", "--out", str(tmp_path / "o.png")]) == 2
    assert "expected a .gif, .mp4 or .avi" in capsys.readouterr().err
    assert not (tmp_path / "o.png").exists()
    pairs = tmp_path / "pairs.json"
    pairs.write_text(json.dumps({"pairs": [["hand", "bottle"], ["hand", "unicorn"]]}))
    assert main(["perceive", str(tiny_video), "--masks", "--pairs", str(pairs), "--out", str(out),
                 "--no-progress"]) == 2
    assert "pairs.json: unknown object class(es) ['unicorn']" in capsys.readouterr().err


def test_object_recorder_agrees_with_the_metrics_and_the_masks(tiny_video):
    from perception.objects import OBJECT_COLUMNS, ObjectRecorder
    from perception.perceive import camera_views

    pairs = pair_set()
    views = camera_views(tiny_video)
    recorder = ObjectRecorder(views, pairs, samples=64)
    df = perceive_video(tiny_video, pairs, views=views, observer=recorder)
    obj = recorder.table()
    assert tuple(obj.columns) == OBJECT_COLUMNS and len(obj) == df["frame"].nunique() * len(pairs.names)
    # an object is seen exactly where its pairs have m1 (no carrying): the two readings of one pass agree
    hand = obj[obj["object"] == "hand"].set_index("frame")["seen"]
    m1 = df[(df["subject"] == "hand") & (df["object"] == "bottle")].set_index("frame")["m1"]
    bottle = obj[obj["object"] == "bottle"].set_index("frame")["seen"]
    assert ((hand & bottle) == m1.notna()).all()
    points = recorder.points()
    seen = obj[obj["seen"]]
    assert len(points) == len(seen) and all(len(p) <= 64 for p in points.values())
    for row in seen.head(20).itertuples(index=False):
        p = points[(row.frame, row.object)]
        lo, hi = np.array([row.wx0, row.wy0, row.wz0]), np.array([row.wx1, row.wy1, row.wz1])
        assert (p >= lo - 1e-5).all() and (p <= hi + 1e-5).all()
        assert lo[0] <= row.cx <= hi[0] and row.kz0 <= row.kz1
    # the image rectangle is the true mask's bounding rectangle
    names = {n: i for i, n in views[0].instance_names.items()}
    row = seen.iloc[len(seen) // 2]
    ids = views[0].masks(int(row.frame))
    v, u = np.nonzero(ids == names[row.object])
    assert (row.u0, row.v0, row.u1, row.v1) == (u.min(), v.min(), u.max() + 1, v.max() + 1)
    assert row.depth > 0
