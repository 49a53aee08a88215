"""The paper's baselines (experiments/estimators: QSRlib 3-D boxes, 2-D bounding boxes, the mesh model) and the
experiment figures: geometry against hand-made cases, ICP against known transforms, the mesh model's relations
against SimKitchen's ground truth at the exact poses, each estimator end to end on a tiny true-mask video, and
the figures' numbers against hand computations."""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from experiments.estimators import mesh as M
from experiments.estimators.bbox2d import BoundingBox2D, rectangle_rcc5
from experiments.estimators.icp import (
    icp,
    pose_matrix,
    rigid_fit,
    transform,
    tree_nearest,
    upright_pose,
)
from experiments.estimators.qsrlib_boxes import QSRlibBoxes, box_rcc5
from experiments.estimators.shapes import part_surface, shape_surface
from experiments.estimators.tracks import OUTPUT_COLUMNS, centre_labels, label_rows
from experiments.simkitchen import scene as S
from perception.boxes import box_centres, box_coverage, lift_centre
from perception.camera import CameraModel
from perception.objects import ObjectRecorder
from perception.pairs import pair_set
from perception.perceive import camera_views, perceive_video
from qsr_kinematics.calculi import QDC_LABELS, QTC27, RCC5
from qsr_kinematics.errors import QSRKError


@dataclass(frozen=True)
class VideoData:
    """The harness' per-video container (experiments/observations.py), the fields the estimators read."""

    name: str
    folder: Path
    source: str
    metrics: pd.DataFrame
    objects: pd.DataFrame
    points: dict
    exact: pd.DataFrame
    camera: CameraModel


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    from experiments.simkitchen.dataset import generate_dataset

    out = tmp_path_factory.mktemp("sk")
    summary = generate_dataset(out, videos=1, seed=3, fps=2.0, duration=6.0, width=320, height=240,
                               progress=False, workers=1)
    folder = out / summary["names"][0]
    pairs, views = pair_set(), camera_views(folder)
    recorder = ObjectRecorder(views, pairs)
    metrics = perceive_video(folder, pairs, None, views=views, observer=recorder)
    return VideoData(folder.name, folder, "true-masks", metrics, recorder.table(), recorder.points(),
                     pd.read_parquet(folder / "tracks.parquet"), views[0].camera)


# ---- QSRlib boxes ---------------------------------------------------------------------------------------------
UNIT = (np.zeros(3), np.ones(3))


@pytest.mark.parametrize("lo,hi,expected", [
    ((2, 0, 0), (3, 1, 1), "DC"),                  # apart along x
    ((1, 0, 0), (2, 1, 1), "DC"),                  # sharing a face: RCC-8 ec, RCC-5 dr
    ((0.5, 0.5, 0.5), (1.5, 1.5, 1.5), "PO"),      # overlapping
    ((0.2, 0.2, 0.2), (0.8, 0.8, 0.8), "PP"),      # strictly inside: ntpp
    ((0.0, 0.2, 0.2), (0.8, 0.8, 0.8), "PP"),      # inside, touching a face: tpp
    ((-1, -1, -1), (2, 2, 2), "PPi"),              # containing
    ((0, 0, 0), (1, 1, 1), "EQ"),
])
def test_box_rcc5_of_hand_made_boxes(lo, hi, expected):
    assert box_rcc5(np.array(lo, float), np.array(hi, float), *UNIT) == expected


def test_box_rcc5_is_empty_without_a_box_and_vectorised():
    lo = np.array([[2, 0, 0], [np.nan] * 3, [0.2] * 3], float)
    hi = np.array([[3, 1, 1], [np.nan] * 3, [0.8] * 3], float)
    assert box_rcc5(lo, hi, np.zeros((3, 3)), np.ones((3, 3))).tolist() == ["DC", "", "PP"]


def test_trimmed_boxes_ignore_stray_points_and_are_in_the_camera_frame():
    from experiments.estimators.qsrlib_boxes import trimmed_boxes

    grid = np.stack(np.meshgrid(*[np.linspace(0, 1, 11)] * 3, indexing="ij"), -1).reshape(-1, 3)   # 1331 points
    stray = np.vstack([grid, [[0.5, 0.5, 9.0]]])                                                  # one far point
    camera = CameraModel(100, 100, 50, 50, camera_to_world=pose_matrix(1.0, 2.0, 3.0, np.pi / 2))
    world = transform(camera.camera_to_world, stray)
    box = trimmed_boxes({(0, "a"): world}, camera, ["a"], 2, 0.01)["a"]
    np.testing.assert_allclose(box[0], [0, 0, 0, 1, 1, 1], atol=1e-9)      # the stray point is cut off
    assert np.isnan(box[1]).all()                                           # frame 1: unseen
    with pytest.raises(QSRKError, match="trim"):
        trimmed_boxes({}, camera, ["a"], 1, 0.5)


def test_centre_labels_of_known_motion():
    t = np.arange(5) * 0.5
    c2 = np.zeros((5, 3))
    c1 = np.stack([3.0 - 0.5 * t, np.zeros(5), np.zeros(5)], axis=1)   # subject approaches at 0.5 m/s
    c1[3] = np.nan                                                      # unseen at frame 3
    lab = centre_labels(t, c1, c2)
    # q1 <- m5 (subject moves, -), q2 <- m4 (object still, 0), q3 <- m3 (distance shrinks, -)
    assert lab["qtc"].tolist() == ["", "-,0,-", "-,0,-", "", ""]
    # distances 3, 2.75, 2.5, -, 2.0 against QDC's boundaries 0.5, 1, 1.5, 2
    assert lab["qdc"].tolist() == ["very_far", "very_far", "very_far", "", "very_far"]


def test_label_rows_follow_the_metric_rows_and_fill_missing_pairs():
    metrics = pd.DataFrame({"sequence": "v", "frame": [1, 0, 1, 0], "subject": ["a", "a", "b", "b"],
                            "object": ["b", "b", "a", "a"]})
    out = label_rows(metrics, {("a", "b"): {"rcc": np.array(["DC", "PO"], object)}})
    assert list(out.columns) == list(OUTPUT_COLUMNS)
    assert out["rcc"].tolist() == ["PO", "DC", "", ""] and (out["qtc"] == "").all()


# ---- 2-D boxes ------------------------------------------------------------------------------------------------
R = np.array([0, 0, 10, 10], float)


@pytest.mark.parametrize("other,expected", [
    ((20, 0, 30, 10), "DC"),        # apart
    ((10, 0, 20, 10), "DC"),        # touching along an edge: no shared area
    ((5, 5, 15, 15), "PO"),
    ((-5, -5, 15, 15), "PP"),       # R inside the other
    ((2, 3, 4, 5), "PPi"),          # the other inside R
    ((0, 0, 10, 10), "EQ"),
])
def test_rectangle_rcc5_from_coverage(other, expected):
    b = np.array(other, float)
    assert rectangle_rcc5(box_coverage(R, b), box_coverage(b, R)) == expected
    assert rectangle_rcc5(np.nan, 0.5) == ""


# ---- shapes and ICP -------------------------------------------------------------------------------------------
def test_surface_samples_lie_on_the_parts():
    box = S.Part("box", (0.08, 0.03), 0.0, 0.22, "m", 0.1, -0.2)
    p = part_surface(box, 0.01) - [0.1, -0.2, 0.0]
    outside = np.maximum(np.abs(p) - [0.08, 0.03, 0.11], 0) + 0 * p
    on_face = np.isclose(np.abs(p[:, 0]), 0.08) | np.isclose(np.abs(p[:, 1]), 0.03) | \
        np.isclose(p[:, 2], 0.0) | np.isclose(p[:, 2], 0.22)
    assert on_face.all() and np.all(outside[:, :2] < 1e-12) and p[:, 2].min() >= 0 and p[:, 2].max() <= 0.22
    ball = part_surface(S.Part("ball", (0.038,), 0.0, 0.076, "m"), 0.005)
    np.testing.assert_allclose(np.linalg.norm(ball - [0, 0, 0.038], axis=1), 0.038)
    cup = part_surface(S.Part("cup", (0.078, 0.071, 0.006), 0.012, 0.075, "m"), 0.01)
    r = np.hypot(cup[:, 0], cup[:, 1])
    assert r.max() == pytest.approx(0.078) and cup[:, 2].min() == pytest.approx(0.012)
    assert np.any(np.isclose(r, 0.071) & (cup[:, 2] > 0.03))   # the cavity's wall is sampled


@pytest.mark.parametrize("upright", [True, False])
def test_rigid_fit_recovers_a_transform_exactly(upright):
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    T = pose_matrix(0.3, -1.2, 0.5, 2.0)
    if not upright:   # tilt too: a rotation about x after the yaw
        c, s = np.cos(0.4), np.sin(0.4)
        T[:3, :3] = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ T[:3, :3]
    np.testing.assert_allclose(rigid_fit(src, transform(T, src), upright), T, atol=1e-10)


def visible_side(points: np.ndarray, eye: np.ndarray) -> np.ndarray:
    """The points nearer to `eye` than the shape's centre along the viewing direction (a depth camera's view
    of a convex shape)."""
    view = points.mean(axis=0) - eye
    return points[(points - points.mean(axis=0)) @ view < 0]


@pytest.mark.parametrize("upright", [True, False])
def test_icp_recovers_a_known_pose_from_the_visible_side(upright):
    cracker = S.SETS["A"]["cracker"]                     # an 0.16 x 0.06 x 0.22 box
    model = shape_surface(cracker, 0.01)
    true = pose_matrix(0.4, 1.8, 0.76, 0.6)
    # the cloud samples the surface more finely than the model and elsewhere, as a depth camera does
    cloud = visible_side(transform(true, shape_surface(cracker, 0.0037)), np.asarray(S.CAMERA_EYE))
    init = pose_matrix(0.43, 1.78, 0.74, 0.45)           # 3-4 cm and 9 degrees off
    fit = icp(tree_nearest(model), cloud, init, iterations=30, upright=upright)
    # compare placed points, not matrices: the box is symmetric under a half turn
    err = np.linalg.norm(transform(fit.pose, model) - transform(true, model), axis=1)
    assert err.max() < 0.002 and fit.rms < 0.005   # rms: the cloud to the 1 cm sample grid
    np.testing.assert_allclose(upright_pose(fit.pose)[:3], [0.4, 1.8, 0.76], atol=0.004)


def test_icp_refuses_an_empty_cloud():
    with pytest.raises(QSRKError, match="cloud"):
        icp(tree_nearest(np.ones((3, 3))), np.zeros((0, 3)), np.eye(4))


# ---- the mesh model -------------------------------------------------------------------------------------------
def exact_poses(poses: pd.DataFrame, T: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (pose [T, 4] x, y, z, yaw in the mesh model's frames, door angle [T]) from poses.parquet.

    Furniture's frame is the world (its parts are in world coordinates): its pose is the identity."""
    out = {}
    for name, g in poses.groupby("name"):
        g = g.sort_values("frame")
        pose = g[["x", "y", "z", "yaw"]].to_numpy(dtype=float)
        if name in ("refrigerator", "dining_table"):
            pose = np.zeros((T, 4))
        out[name] = (pose, g["door_angle"].to_numpy(dtype=float))
    return out


def test_mesh_relations_at_the_exact_poses_are_the_ground_truth(video):
    shapes = M.simkitchen_shapes("A")
    t = video.exact.drop_duplicates("frame")["t"].to_numpy()
    poses = exact_poses(pd.read_parquet(video.folder / "poses.parquet"), len(t))
    seen = np.ones(len(t), bool)
    for s, o in pair_set().pairs:
        a = M.placed_solid(shapes[s], *poses[s]) if shapes[s].hinge else M.placed_solid(shapes[s], poses[s][0])
        b = M.placed_solid(shapes[o], *poses[o]) if shapes[o].hinge else M.placed_solid(shapes[o], poses[o][0])
        lab = M.pair_labels(t, a, b, seen, seen)
        truth = video.exact[(video.exact["subject"] == s) & (video.exact["object"] == o)].sort_values("frame")
        for col in ("rcc", "qtc", "qdc"):
            assert lab[col].tolist() == truth[col].tolist(), (s, o, col)


def test_mesh_fit_on_true_mask_clouds_finds_the_poses(video):
    poses = pd.read_parquet(video.folder / "poses.parquet")
    shapes = M.simkitchen_shapes("A")
    T = video.metrics["frame"].max() + 1
    for name in ("human", "hand", "bowl"):     # the objects seen in this video (no bottle, no apple)
        clouds = [video.points.get((k, name)) for k in range(T)]
        fitted, _ = M.fit_poses(shapes[name], clouds)
        true = poses[poses["name"] == name].sort_values("frame")[["x", "y", "z"]].to_numpy()
        seen = np.isfinite(fitted[:, 0])
        assert seen.sum() >= 3
        err = np.linalg.norm(fitted[seen, :3] - true[seen], axis=1)
        assert np.median(err) < 0.03, (name, err)   # measured medians: 1.7, 0.9 and 1.4 cm


def test_mesh_door_angle_is_fitted():
    """The refrigerator's cloud at a 66-degree opening (the visible side of its body and door): the fitted
    angle is within a grid step; the body stays at the scene's layout (the identity pose)."""
    shapes = M.simkitchen_shapes("A")
    fridge = shapes["refrigerator"]
    door = transform(pose_matrix(*S.HINGE, 0.0, float(S.door_yaw(np.radians(66)))), fridge.hinge.surface)
    cloud = visible_side(np.concatenate([door, fridge.surface]), np.asarray(S.CAMERA_EYE))
    rng = np.random.default_rng(1)
    cloud = cloud[rng.choice(len(cloud), 256, replace=False)]
    pose, angle = M.ObjectTracker(fridge).step(cloud)
    assert abs(np.degrees(angle) - 66) <= 4.5 and not np.any(pose)
    closed = transform(pose_matrix(*S.HINGE, 0.0, float(S.door_yaw(0.0))), fridge.hinge.surface)
    cloud = visible_side(np.concatenate([closed, fridge.surface]), np.asarray(S.CAMERA_EYE))
    assert M.ObjectTracker(fridge).step(cloud[rng.choice(len(cloud), 256, replace=False)])[1] == 0.0


# ---- end to end on a true-mask video --------------------------------------------------------------------------
def both_seen_accuracy(pred: pd.DataFrame, video: VideoData) -> dict[str, float]:
    seen = video.metrics["m1"].notna().to_numpy()
    truth = video.exact.set_index(["frame", "subject", "object"]).loc[
        list(zip(pred["frame"], pred["subject"], pred["object"], strict=True))]
    out = {}
    for c in ("rcc", "qtc", "qdc"):
        scored = seen & (truth[c].to_numpy() != "")
        out[c] = 100 * float(np.mean(pred[c].to_numpy()[scored] == truth[c].to_numpy()[scored]))
    return out


# Pooled accuracies on the steps where both objects are seen, measured on this video (seed 3, 12 frames at
# 320 x 240): QSRlib 100 / 93.3 / 75.8, 2-D box 89.4 / 92.5 / 75.8, mesh 94.7 / 95.8 / 97.0 (RCC / QTC / QDC).
# The bounds leave room for small changes and keep the orderings that matter: the mesh model's centroids
# are the solids' (QDC near exact); box centres are not.
@pytest.mark.parametrize("make,bounds", [
    (QSRlibBoxes, (90, 80, 65)),
    (BoundingBox2D, (75, 80, 65)),
    (M.MeshModel, (85, 85, 90)),
])
def test_estimator_end_to_end(video, make, bounds):
    estimator = make()
    pred = estimator.predict(estimator.fit([video]), [video], mode="filter")
    assert list(pred.columns) == list(OUTPUT_COLUMNS) and len(pred) == len(video.metrics)
    keys = ["sequence", "frame", "subject", "object"]
    assert (pred[keys].to_numpy() == video.metrics[keys].to_numpy()).all()
    for col, vocab in (("rcc", RCC5), ("qtc", QTC27), ("qdc", QDC_LABELS)):
        assert set(pred[col]) <= {*vocab, ""}
    seen = video.metrics["m1"].notna().to_numpy()
    if estimator.name != "2-D bounding box":    # the 3-D methods need both clouds, exactly as m1 does
        assert ((pred["rcc"] != "").to_numpy() == seen).all()
    acc = both_seen_accuracy(pred, video)
    assert [acc[c] >= b for c, b in zip(("rcc", "qtc", "qdc"), bounds, strict=True)] == [True] * 3, acc
    with pytest.raises(QSRKError, match="mode"):
        estimator.predict(None, [video], mode="viterbi")


def test_bbox_centres_are_the_recorded_rectangles_lifted_at_their_depth(video):
    """box_tracks' m2 (through its own depth reading) equals |lift(a) - lift(b)| from the objects table's
    rectangles and median depths."""
    from experiments.estimators.bbox2d import rectangles_table
    from perception.boxes import box_tracks

    t = video.metrics.drop_duplicates("frame")["t"].to_numpy()
    boxes = rectangles_table(video.name, video.objects, t)
    tracks = box_tracks(boxes, [("hand", "dining_table")], camera=video.camera, depth_dir=video.folder / "depth")
    obj = video.objects.set_index(["frame", "object"])
    row = tracks.dropna(subset=["m2"]).iloc[0]
    centres = [lift_centre(box_centres(obj.loc[(row["frame"], n), ["u0", "v0", "u1", "v1"]].to_numpy(float)),
                           obj.loc[(row["frame"], n), "depth"], video.camera) for n in ("hand", "dining_table")]
    assert row["m2"] == pytest.approx(np.linalg.norm(centres[0] - centres[1]), rel=1e-6)  # float32 depth


# ---- figures --------------------------------------------------------------------------------------------------
def toy_predictions() -> pd.DataFrame:
    """Two estimators, two pairs, four steps each; accuracies by hand below."""
    rows = []
    for est, rcc in (("QSRNet", ["DC", "DC", "PO", "PO", "DC", "PO", "", "PO"]),
                     ("QSRlib", ["DC", "PO", "PO", "PO", "DC", "DC", "DC", "DC"])):
        for i, (s, o) in enumerate([("hand", "bottle"), ("human", "refrigerator")]):
            for k in range(4):
                rows.append({"estimator": est, "mode": "filter", "fold": 0, "sequence": "v", "frame": k,
                             "subject": s, "object": o, "rcc": rcc[4 * i + k], "qtc": "0,0,0",
                             "qdc": "close", "rcc_true": ["DC", "DC", "PO", "PO"][k],
                             "qtc_true": "" if k == 0 else "0,0,0", "qdc_true": "close", "both_seen": True})
    smooth = pd.DataFrame(rows).assign(mode="smooth", rcc="PPi")   # must be ignored in filter mode
    return pd.concat([pd.DataFrame(rows), smooth], ignore_index=True)


def is_png(path: Path) -> bool:
    return path.stat().st_size > 1000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_pair_accuracy_bars_plot_the_hand_computed_accuracies(tmp_path):
    from experiments.figures import pair_accuracy_bars

    tables = pair_accuracy_bars(toy_predictions(), tmp_path / "bars.png")
    assert is_png(tmp_path / "bars.png")
    rcc = tables["rcc"]
    assert list(rcc.index) == ["human-refrigerator", "hand-bottle"]           # Table I order
    assert list(rcc.columns) == ["QSRNet", "QSRlib"]
    # QSRNet: hand-bottle 4/4, human-refrigerator DC,PO,"",PO vs DC,DC,PO,PO -> 2/4; QSRlib: 3/4 and 2/4
    assert rcc.loc["hand-bottle"].tolist() == [100.0, 75.0]
    assert rcc.loc["human-refrigerator"].tolist() == [50.0, 50.0]
    assert (tables["qtc"] == 100.0).all().all()    # QTC's unlabelled first step is not scored
    missing = toy_predictions()
    missing.loc[missing["rcc"] == "", "rcc"] = None                              # a missing label: wrong too
    missing.loc[missing["qtc_true"] == "", "qtc_true"] = np.nan                  # and unscored in the truth
    again = pair_accuracy_bars(missing, tmp_path / "bars2.png")
    assert all(again[c].equals(tables[c]) for c in tables)


def test_confusion_matrices_are_row_normalised_counts(tmp_path):
    from experiments.figures import NONE, confusion_matrices

    mats = confusion_matrices(toy_predictions(), tmp_path / "confusion.png", estimator="QSRNet")
    assert is_png(tmp_path / "confusion.png")
    rcc = mats["rcc"]
    # true DC (4 steps): predicted DC, DC, DC, PO; true PO (4): PO, PO, none, PO
    assert rcc.loc["DC", "DC"] == 0.75 and rcc.loc["DC", "PO"] == 0.25
    assert rcc.loc["PO", "PO"] == 0.75 and rcc.loc["PO", NONE] == 0.25
    assert rcc.loc["EQ"].isna().all() and mats["qtc"].shape == (27, 28)
    with pytest.raises(QSRKError, match="estimator"):
        confusion_matrices(toy_predictions(), tmp_path / "x.png", estimator="nobody")


@pytest.fixture(scope="module")
def fitted(video):
    from qsr_kinematics.learning import fit
    from qsr_kinematics.spec import qsrnet

    return fit(qsrnet(), video.metrics)


def test_marginals_over_time_are_the_filtered_marginals(video, fitted, tmp_path):
    from experiments.figures import marginals_over_time

    marg = marginals_over_time(fitted, video.metrics, video.exact, "hand", "bottle", tmp_path / "m.png")
    assert is_png(tmp_path / "m.png")
    T = video.metrics["frame"].nunique()
    assert [m.shape for m in marg.values()] == [(T, 5), (T, 27), (T, 5)]
    for m in marg.values():
        np.testing.assert_allclose(m.to_numpy().sum(axis=1), 1.0, atol=1e-5)


def test_kinematic_cpt_shows_the_transition_table_of_R(fitted, tmp_path):
    from experiments.figures import kinematic_cpt
    from qsr_kinematics.model_io import Model

    spec = fitted.spec
    r = spec.index("R")
    known = np.random.default_rng(0).dirichlet(np.ones(5), size=(5, 27)).astype(np.float32)
    trans = tuple(known if v == r else t for v, t in enumerate(fitted.params.transitions))
    model = Model(spec, fitted.params._replace(transitions=trans))
    table = kinematic_cpt(model, tmp_path / "cpt.png")
    assert is_png(tmp_path / "cpt.png") and table.shape == (135, 5)
    # the row "PO | +,0,-" is P(R' | R = PO, Q = +,0,-): parents (R, Q) in that order
    np.testing.assert_allclose(table.loc["PO | +,0,-"].to_numpy(), known[1, QTC27.index("+,0,-")])
    np.testing.assert_allclose(table.sum(axis=1), 1.0, atol=1e-5)


def test_estimators_validate_their_inputs(video):
    """Unseen everywhere -> empty labels, not an error; unknown shapes and broken frame numbers -> QSRKError."""
    from experiments.estimators import bbox2d
    from experiments.estimators.tracks import frame_times

    blind = video.objects.assign(u0=np.nan, v0=np.nan, u1=np.nan, v1=np.nan)
    out = bbox2d.video_labels(video.metrics, blind, video.camera, video.folder / "depth")
    assert len(out) == len(video.metrics) and (out[["rcc", "qtc", "qdc"]] == "").all().all()
    renamed = video.metrics.replace({"subject": {"hand": "paw"}})
    with pytest.raises(QSRKError, match="paw"):
        M.video_labels(renamed, video.points, M.simkitchen_shapes("A"))
    with pytest.raises(QSRKError, match="frame"):
        frame_times(video.metrics[video.metrics["frame"] != 1])
    with pytest.raises(QSRKError, match="object_set"):
        M.MeshModel(object_set="C")
