"""SimKitchen: exact geometry, ground-truth labels, rendering against the true surfaces, determinism, output."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pandas as pd
import pytest

from experiments.simkitchen import activities as A
from experiments.simkitchen import cli
from experiments.simkitchen import dataset as D
from experiments.simkitchen import groundtruth as G
from experiments.simkitchen import scene as S
from experiments.simkitchen.frames import VideoRenderer
from experiments.simkitchen.geometry import Ball, Prism, piece_distance, prism_distance, solid_distance
from experiments.simkitchen.render import depth_sigma
from qsr_kinematics.calculi import QDC_LABELS, QTC27, RCC5, Thresholds
from qsr_kinematics.errors import QSRKError
from qsr_kinematics.tracks import read_tracks, tracks_to_batch, validate_tracks

LABELS = {"rcc": RCC5, "qtc": QTC27, "qdc": QDC_LABELS}
TABLE_I = [
    ("human", "refrigerator"), ("human", "dining_table"), ("human", "bottle"), ("human", "bowl"),
    ("human", "apple"), ("human", "cracker"), ("hand", "refrigerator"), ("hand", "dining_table"),
    ("hand", "bottle"), ("hand", "bowl"), ("hand", "apple"), ("hand", "cracker"),
    ("refrigerator", "bottle"), ("refrigerator", "bowl"), ("refrigerator", "apple"), ("refrigerator", "cracker"),
    ("dining_table", "bottle"), ("dining_table", "bowl"), ("dining_table", "apple"), ("dining_table", "cracker"),
]


def _frame(solids: dict, k: int) -> dict:
    """The solids at one frame (piece fields indexed at k)."""
    return {n: tuple(type(p)(*(np.asarray(f)[k] for f in p)) for p in s) for n, s in solids.items()}


# --- exact geometry -------------------------------------------------------------------------------------------
def _boundary(p: Prism, n: int = 400) -> np.ndarray:
    """Points [n, 2] on the boundary of a rounded section (dense sampling, for brute force)."""
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    su, sv = np.sign(np.cos(ang)), np.sign(np.sin(ang))
    # core corner in the direction's quadrant plus rad along the direction: covers the rounded boundary; the
    # straight edges are sampled by walking along the sides
    t = np.linspace(-1, 1, n // 4)
    ex, ey = np.full_like(t, p.hx + p.rad), np.full_like(t, p.hy + p.rad)
    sides = np.concatenate([np.stack([ex, t * p.hy], 1), np.stack([-ex, t * p.hy], 1),
                            np.stack([t * p.hx, ey], 1), np.stack([t * p.hx, -ey], 1)])
    corners = np.stack([su * p.hx + p.rad * np.cos(ang), sv * p.hy + p.rad * np.sin(ang)], 1)
    pts = np.concatenate([corners, sides])
    c, s = np.cos(p.yaw), np.sin(p.yaw)
    return np.stack([p.cx + c * pts[:, 0] - s * pts[:, 1], p.cy + s * pts[:, 0] + c * pts[:, 1]], 1)


def test_prism_distance_matches_brute_force():
    rng = np.random.default_rng(3)
    for _ in range(30):
        a = Prism(0.0, 0.0, *rng.uniform(0, 0.3, 2), rng.uniform(-3, 3), rng.uniform(0, 0.1), 0.0, 1.0)
        b = Prism(*rng.uniform(-1, 1, 2), *rng.uniform(0, 0.3, 2), rng.uniform(-3, 3), rng.uniform(0, 0.1),
                  *np.sort(rng.uniform(-0.5, 1.5, 2)))
        pa, pb = _boundary(a), _boundary(b)
        brute_xy = np.sqrt(((pa[:, None] - pb[None]) ** 2).sum(-1)).min()
        exact = float(prism_distance(a, b))
        gap = max(0.0, b.z0 - a.z1, a.z0 - b.z1)
        if exact > 0 and exact > gap + 1e-9:  # separated in xy: the sampled boundaries bound the distance
            assert np.hypot(brute_xy, gap) == pytest.approx(exact, abs=3e-3)
        # a point sampled on each boundary can never be closer than the exact distance
        assert np.hypot(brute_xy, gap) >= exact - 1e-9


def test_ball_distance_and_overlap_is_zero():
    box = Prism(0.0, 0.0, 0.5, 0.5, 0.3, 0.0, 0.0, 1.0)
    assert float(piece_distance(Ball(0.0, 0.0, 2.0, 0.5), box)) == pytest.approx(0.5)
    assert float(piece_distance(Ball(0.2, 0.1, 0.5, 0.1), box)) == 0.0
    assert float(piece_distance(Ball(3.0, 0.0, 0.5, 0.5), Ball(0.0, 0.0, 0.5, 0.5))) == pytest.approx(2.0)


# --- hand-built configurations ------------------------------------------------------------------------------
def _hand_built(item_pose, hand_xyz, door=0.0, object_set="A"):
    """Two steps (t = 0, 0.25 s) of states with the bottle at item_pose [2, 4] and the hand at [2, 3]."""
    far = np.array([[-0.58, 1.85, S.TABLE_TOP, 0.0]] * 2)
    st = {"t": np.array([0.0, 0.25]), "torso": np.array([[0.45, 0.8, np.pi / 2]] * 2),
          "hand": np.asarray(hand_xyz, dtype=float), "door": np.array([door, door]),
          "bottle": np.asarray(item_pose, dtype=float)}
    for i, name in enumerate(("bowl", "apple", "cracker")):
        st[name] = far + np.array([0.25 * (i + 1), 0, 0, 0])
    return G.solids_at(st, S.object_parts(object_set)), st["t"]


def _truth(solids, t, a, b):
    return G.pair_truth(t, solids[a], solids[b], Thresholds())


def test_hand_touching_bottle_is_po_and_apart_is_dc():
    bottle = np.array([[0.15, 1.85, S.TABLE_TOP, 0.0]] * 2)
    parts = S.object_parts("A")["bottle"]
    grasp = A.grasp_point(parts, bottle[0], np.array([0.0, -1.0]))
    solids, t = _hand_built(bottle, [grasp + [0, 0.30, 0], grasp])  # the hand arrives at 1.2 m/s
    r = _truth(solids, t, "hand", "bottle")
    assert r["m1"][1] == pytest.approx(0.0, abs=1e-9) and list(r["rcc"]) == ["DC", "PO"]
    assert r["m3"][1] == pytest.approx(-1.2, abs=0.05)
    assert r["qtc"][0] == "" and r["qtc"][1] == "-,0,-"  # hand moves towards the still bottle
    assert list(r["qdc"]) == ["very_close", "very_close"]
    r = _truth(solids, t, "bottle", "hand")  # the converse orientation
    assert list(r["rcc"]) == ["DC", "PO"] and r["qtc"][1] == "0,-,-"
    # 5 mm away is still contact (tolerance 1 cm); 2 cm away is DC
    for gap, lab in ((0.005, "PO"), (0.02, "DC")):
        solids, t = _hand_built(bottle, [grasp + [0, gap, 0]] * 2)
        r = _truth(solids, t, "hand", "bottle")
        assert r["m1"][0] == pytest.approx(gap, abs=1e-6) and r["rcc"][0] == lab


def test_bottle_inside_closed_refrigerator_is_pp_and_ppi():
    slot = next(s for s in S.SLOTS if s.name == "fridge_up_l")
    bottle = np.array([[slot.x, slot.y, slot.z, 0.4]] * 2)
    solids, t = _hand_built(bottle, [[0.6, 1.2, 1.0]] * 2, door=0.0)
    assert list(_truth(solids, t, "bottle", "refrigerator")["rcc"]) == ["PP", "PP"]
    r = _truth(solids, t, "refrigerator", "bottle")
    assert list(r["rcc"]) == ["PPi", "PPi"] and r["m1"][0] == 0.0 and r["qtc"][1] == "0,0,0"
    assert list(_truth(solids, t, "hand", "refrigerator")["rcc"]) == ["DC", "DC"]
    # half-way through the opening: overlaps the region without being inside it
    half = bottle + np.array([0, slot.y - S.FRIDGE_Y[0] + 0.0, 0, 0]) * -1
    solids, t = _hand_built(half, [[0.6, 1.2, 1.0]] * 2, door=np.radians(70))
    assert list(_truth(solids, t, "refrigerator", "bottle")["rcc"]) == ["PO", "PO"]


def test_objects_apart_are_dc_with_exact_distance():
    bottle = np.array([[0.15, 1.85, S.TABLE_TOP + 0.30, 0.0]] * 2)  # held 30 cm above the table top
    solids, t = _hand_built(bottle, [[0.6, 1.2, 1.0]] * 2)
    r = _truth(solids, t, "dining_table", "bottle")
    assert list(r["rcc"]) == ["DC", "DC"] and r["m1"][0] == pytest.approx(0.30, abs=1e-9)
    bottle[:, 2] = S.TABLE_TOP  # standing on the table: touching, PO
    solids, t = _hand_built(bottle, [[0.6, 1.2, 1.0]] * 2)
    assert list(_truth(solids, t, "dining_table", "bottle")["rcc"]) == ["PO", "PO"]


def test_table_one_pairs_in_order():
    assert list(G.PAIRS) == TABLE_I
    _, t, states = D.simulate_video(0, 0, "A", fps=2.0, duration=3.0)
    script = A.plan_video(D.video_rngs(0, 0)[0], "A", 3.0)
    df = G.tracks_table("v", states, script.parts)
    first = df[df["frame"] == 0]
    assert list(zip(first["subject"], first["object"], strict=True)) == TABLE_I
    batch = tracks_to_batch(df, label_sets=LABELS)
    assert list(zip(batch.keys["subject"], batch.keys["object"], strict=True)) == TABLE_I


# --- rendering against the true geometry ----------------------------------------------------------------------
def test_depth_backprojects_onto_the_true_surfaces():
    script, t, states = D.simulate_video(0, 2, "A", fps=4.0, duration=30.0)
    renderer = VideoRenderer(160, 120, np.random.default_rng(5))
    cam = renderer.cam
    solids = G.solids_at(states, script.parts)
    checked = set()
    for k in range(0, len(t), 9):
        fr = renderer.render_state(states, k, script.parts)
        sol = _frame(solids, k)
        for name in G.TRACKED:
            on = fr.mask == S.INSTANCES[name]
            if on.sum() < 3:
                continue
            vv, uu = np.nonzero(on)
            for depth, exact in ((fr.exact_depth[vv, uu], True), (fr.depth[vv, uu] / cam.depth_scale, False)):
                keep = depth > 0
                d = depth[keep].astype(float)
                pc = np.stack([(uu[keep] - cam.cx) * d / cam.fx, (vv[keep] - cam.cy) * d / cam.fy, d], 1)
                pw = pc @ cam.R_wc.T + cam.C
                pts = Ball(pw[:, 0], pw[:, 1], pw[:, 2], np.zeros(len(pw)))
                dist = np.min([piece_distance(pts, p) for p in sol[name]], axis=0)
                if exact:  # noise-free depth: on the surface to float32 precision
                    assert dist.max() < 1e-3, (k, name, dist.max())
                else:  # noisy depth: within the sensor noise, which grows with distance
                    assert np.mean(dist <= 4 * depth_sigma(d) + 1e-3) > 0.98, (k, name)
            checked.add(name)
    assert {"human", "hand", "refrigerator", "dining_table"} <= checked and len(checked) >= 6


def test_depth_noise_grows_and_edges_drop():
    assert 0.001 <= depth_sigma(0.5) <= 0.002 and 0.01 <= depth_sigma(3.0) <= 0.02
    script, t, states = D.simulate_video(0, 0, "A", fps=4.0, duration=5.0)
    fr = VideoRenderer(160, 120, np.random.default_rng(0)).render_state(states, 0, script.parts)
    valid = fr.depth > 0
    err = fr.depth[valid] / 1000.0 - fr.exact_depth[valid]
    z = fr.exact_depth[valid]
    lo, hi = np.quantile(z, [0.2, 0.8])
    for sel in (z < lo, z > hi):  # the noise follows the model sigma(z) = 1 mm + 1.5 mm z^2
        assert 0.7 < np.std(err[sel]) / np.mean(depth_sigma(z[sel])) < 1.4
    assert np.std(err[z > hi]) > 1.3 * np.std(err[z < lo])
    assert 0.001 < 1 - valid.mean() < 0.2  # some missing readings, not many
    # missing readings concentrate on depth edges
    edge = np.zeros_like(valid)
    edge[:, 1:] |= np.abs(np.diff(fr.exact_depth, axis=1)) > 0.1
    edge[1:, :] |= np.abs(np.diff(fr.exact_depth, axis=0)) > 0.1
    assert (~valid[edge]).mean() > 5 * (~valid[~edge]).mean()
    assert fr.rgb.dtype == np.uint8 and fr.depth.dtype == np.uint16 and fr.mask.dtype == np.uint8


def test_occlusion_door_hides_the_inside():
    script, t, states = D.simulate_video(0, 0, "A", fps=4.0, duration=3.0)
    inside = next(s for s in S.SLOTS if s.name == "fridge_up_r")
    states = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in states.items()}
    states["apple"][:] = [inside.x, inside.y, inside.z, 0.0]
    r = VideoRenderer(160, 120, np.random.default_rng(0))
    states["door"][:] = 0.0
    assert (r.render_state(states, 0, script.parts).mask == S.INSTANCES["apple"]).sum() == 0
    states["door"][:] = np.radians(70)
    assert (r.render_state(states, 0, script.parts).mask == S.INSTANCES["apple"]).sum() > 0


# --- the script is physically valid -------------------------------------------------------------------------
def test_scripts_are_physically_valid():
    for index in range(4):
        script, t, states = D.simulate_video(1, index, "B", fps=10.0, duration=30.0)
        df = G.tracks_table("v", states, script.parts)
        human = df[df["subject"] == "human"]
        assert (human["rcc"] == "DC").all()  # the torso never bumps into furniture or items
        hand_table = df[(df["subject"] == "hand") & (df["object"] == "dining_table")]
        assert (hand_table["rcc"] == "DC").all()  # items are held clear of the table top
        solids = G.solids_at(states, script.parts)
        for i, a in enumerate(S.ITEMS):  # items never run into each other
            for b in S.ITEMS[i + 1:]:
                assert (solid_distance(solids[a], solids[b]) > 0).all(), (index, a, b)
        door = np.repeat(states["door"], len(G.PAIRS))
        inside_motion = df["rcc"].isin(["PO"]) & (df["subject"] == "refrigerator")
        assert (door[inside_motion.to_numpy()] > np.radians(45)).all()  # items pass the front only when open
        hand_in = (df["subject"] == "hand") & (df["object"] == "refrigerator") & (df["rcc"] == "PP")
        assert (door[hand_in.to_numpy()] > np.radians(45)).all()
        names = [a.name for a in script.activities]
        assert set(names) <= {"approach", "open", "close", "pick", "place"}
        assert script.activities[-1].t0 < 30.0 and len(script.activities) >= 3
        # a moving item is held: it touches the hand (PO)
        for name in S.ITEMS:
            moving = np.r_[False, np.linalg.norm(np.diff(states[name][:, :3], axis=0), axis=1) > 1e-9]
            r = df[(df["subject"] == "hand") & (df["object"] == name)]["rcc"].to_numpy()
            assert (r[moving] == "PO").all()


def test_trajectories_do_not_depend_on_the_frame_rate():
    _, t4, s4 = D.simulate_video(7, 3, "A", fps=4.0, duration=10.0)
    _, t2, s2 = D.simulate_video(7, 3, "A", fps=2.0, duration=10.0)
    for key in ("torso", "hand", "door", *S.ITEMS):
        np.testing.assert_allclose(s4[key][::2], s2[key], atol=1e-12)


def test_motions_pause_and_vary():
    _, t, states = D.simulate_video(0, 1, "A", fps=4.0, duration=30.0)
    script = A.plan_video(D.video_rngs(0, 1)[0], "A", 30.0)
    df = G.tracks_table("v", states, script.parts)
    q = df.loc[df["qtc"] != "", "qtc"].str.split(",", expand=True)
    for i in range(3):
        assert set(q[i]) == {"-", "0", "+"}
    speed = np.linalg.norm(np.diff(states["hand"], axis=0), axis=1) * 4.0
    assert (speed < 1e-9).any() and speed.max() > 0.3


# --- determinism, output, inputs --------------------------------------------------------------------------------
def test_determinism_given_a_seed():
    a = D.simulate_video(3, 1, "A", 4.0, 5.0)[2]
    b = D.simulate_video(3, 1, "A", 4.0, 5.0)[2]
    c = D.simulate_video(4, 1, "A", 4.0, 5.0)[2]
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert any(not np.array_equal(a[k], c[k]) for k in ("torso", "hand", *S.ITEMS))
    script = A.plan_video(D.video_rngs(3, 1)[0], "A", 5.0)
    f1 = VideoRenderer(64, 48, D.video_rngs(3, 1)[1]).render_state(a, 2, script.parts)
    f2 = VideoRenderer(64, 48, D.video_rngs(3, 1)[1]).render_state(b, 2, script.parts)
    for x, y in zip(f1, f2, strict=True):
        np.testing.assert_array_equal(x, y)


def test_generate_dataset_writes_the_layout(tmp_path):
    summary = D.generate_dataset(tmp_path / "ds", videos=2, seed=1, object_set="B", fps=2.0, width=48, height=36,
                                 duration=3.0, progress=False, workers=1)
    assert summary["frames"] == 12 and summary["rows"] == 12 * 20
    root = read_tracks(tmp_path / "ds" / "tracks.parquet")
    validate_tracks(root, label_sets=LABELS)
    assert list(root["sequence"].unique()) == summary["names"]
    assert set(root["subject"]) | set(root["object"]) == set(G.TRACKED)
    vdir = tmp_path / "ds" / summary["names"][1]
    cam = json.loads((vdir / "camera.json").read_text())
    assert cam["width"] == 48 and cam["depth_scale"] == 1000.0 and np.shape(cam["camera_to_world"]) == (4, 4)
    objs = json.loads((vdir / "objects.json").read_text())
    assert objs["object_set"] == "B" and {o["name"]: o["id"] for o in objs["instances"]} == S.INSTANCES
    depth = cv2.imread(str(vdir / "depth" / "000005.png"), cv2.IMREAD_UNCHANGED)
    mask = cv2.imread(str(vdir / "masks" / "000005.png"), cv2.IMREAD_UNCHANGED)
    rgb = cv2.imread(str(vdir / "rgb" / "000005.png"))
    assert depth.dtype == np.uint16 and depth.shape == (36, 48) and mask.dtype == np.uint8 and rgb.shape == (36, 48, 3)
    poses = pd.read_parquet(vdir / "poses.parquet")
    assert len(poses) == 6 * len(G.TRACKED)
    one = read_tracks(vdir / "tracks.parquet")
    pd.testing.assert_frame_equal(one.reset_index(drop=True),
                                  root[root["sequence"] == summary["names"][1]].reset_index(drop=True))
    # the first step of each track has no QTC, the rest do; m1 >= 0
    assert (one.loc[one["frame"] == 0, "qtc"] == "").all() and (one.loc[one["frame"] > 0, "qtc"] != "").all()
    assert (one["m1"] >= 0).all() and one[["m1", "m2"]].notna().all().all()


def test_object_sets_share_roles_but_differ_in_shape():
    a, b = S.object_parts("A"), S.object_parts("B")
    assert set(a) == set(b) == set(S.ITEMS)
    for name in S.ITEMS:
        assert a[name] != b[name]
        assert [p.kind for p in a[name]] != [p.kind for p in b[name]] or S.height(a[name]) != S.height(b[name])


@pytest.mark.parametrize("kwargs, field", [
    ({"object_set": "C"}, "object_set"), ({"fps": 0.0}, "fps"), ({"fps": -2.0}, "fps"), ({"width": 8}, "width"),
    ({"height": 10}, "height"), ({"videos": 0}, "videos"), ({"duration": 0.0}, "duration"),
])
def test_bad_input_names_the_field(tmp_path, kwargs, field):
    with pytest.raises(QSRKError) as err:
        D.generate_dataset(tmp_path, progress=False, **kwargs)
    assert field in str(err.value) and "expected" in str(err.value) and "got" in str(err.value)
    assert isinstance(err.value, ValueError)


def test_cli_simulate(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["simulate", "--out", str(tmp_path / "o"), "--videos", "1", "--seed", "2",
                              "--object-set", "A", "--fps", "2", "--width", "32", "--height", "24",
                              "--duration", "2", "--no-progress", "--workers", "1"])
    assert args.func is cli.run and args.object_set == "A" and args.fps == 2.0
    assert args.func(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frames"] == 4 and (tmp_path / "o" / "tracks.parquet").exists()
    bad = parser.parse_args(["simulate", "--out", str(tmp_path / "p"), "--object-set", "C"])
    with pytest.raises(QSRKError, match="object_set"):
        bad.func(bad)
    assert cli.main(["simulate", "--out", str(tmp_path / "q"), "--fps", "-1"]) == 2



def test_simulate_never_writes_over_another_data_set_or_other_files(tmp_path, capsys):
    """qsrk simulate into a folder that holds a data set of other parameters (it rewrote dataset.json and the
    root tracks.parquet for its own videos and left the others stale: two data sets mixed) or other files is
    refused before any work; a folder of the same parameters is regenerated (video i is the same whatever the
    count), and so is an interrupted rendering (video folders, no dataset.json)."""
    small = dict(videos=1, seed=2, object_set="A", fps=2.0, width=32, height=24, duration=2.0, progress=False,
                 workers=1)
    first = D.generate_dataset(tmp_path / "ds", **small)
    truth = (tmp_path / "ds" / "tracks.parquet").read_bytes()
    summary = (tmp_path / "ds" / "dataset.json").read_text()
    argv = ["simulate", "--out", str(tmp_path / "ds"), "--videos", "1", "--seed", "2", "--fps", "2", "--width",
            "48", "--height", "24", "--duration", "2", "--no-progress", "--workers", "1"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "dataset.json: width: expected 48 for this video set, got 32" in err
    assert (tmp_path / "ds" / "tracks.parquet").read_bytes() == truth
    assert (tmp_path / "ds" / "dataset.json").read_text() == summary
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(QSRKError, match="expected a new or empty folder .* which holds notes.txt"):
        D.generate_dataset(tmp_path / "mine", **small)
    assert sorted(p.name for p in (tmp_path / "mine").iterdir()) == ["notes.txt"]
    with pytest.raises(QSRKError, match="expected a folder, got the file"):
        D.generate_dataset(tmp_path / "mine" / "notes.txt", **small)
    again = D.generate_dataset(tmp_path / "ds", **{**small, "videos": 2})  # the same rendering, extended
    assert again["names"][0] == first["names"][0]
    pd.testing.assert_frame_equal(read_tracks(tmp_path / "ds" / first["names"][0] / "tracks.parquet"),
                                  read_tracks(tmp_path / "ds" / "tracks.parquet").query(
                                      f"sequence == '{first['names'][0]}'").reset_index(drop=True))
    (tmp_path / "ds" / "dataset.json").unlink()  # an interrupted rendering: dataset.json is written last
    assert D.rendered_videos(tmp_path / "ds", D.render_params("A", 2, 2.0, 32, 24, 2.0)) == 0
    D.generate_dataset(tmp_path / "ds", **small)
    assert json.loads((tmp_path / "ds" / "dataset.json").read_text())["videos"] == 1

# --- a second camera and the depth-noise factor (issue #10's sweeps) -----------------------------------------
def test_a_second_camera_leaves_the_first_as_it_was_and_perception_stitches_both(tmp_path):
    import json

    import cv2

    from perception.perceive import camera_views

    kw = dict(seed=2, object_set="A", fps=1.0, width=96, height=72, duration=4.0)
    one = D.generate_video(tmp_path / "one", 0, **kw)
    two = D.generate_video(tmp_path / "two", 0, cameras=2, **kw)
    pd.testing.assert_frame_equal(one["tracks"], two["tracks"])  # the truth does not depend on the cameras
    v1, v2 = tmp_path / "one" / one["name"], tmp_path / "two" / two["name"]
    assert not (v2 / "rgb").exists() and {p.name for p in v2.iterdir()} >= {"cam0", "cam1", "tracks.parquet"}
    for sub in ("rgb", "depth", "masks"):
        for k in range(one["frames"]):
            a = cv2.imread(str(v1 / sub / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
            b = cv2.imread(str(v2 / "cam0" / sub / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
            np.testing.assert_array_equal(a, b)
    other = cv2.imread(str(v2 / "cam1" / "masks" / "000002.png"), cv2.IMREAD_UNCHANGED)
    assert not np.array_equal(other, cv2.imread(str(v1 / "masks" / "000002.png"), cv2.IMREAD_UNCHANGED))
    cams = [json.loads((v2 / f"cam{c}" / "camera.json").read_text()) for c in (0, 1)]
    centres = [np.asarray(c["camera_to_world"])[:3, 3] for c in cams]
    np.testing.assert_allclose(centres[0], S.CAMERA_POSES[0][0])
    np.testing.assert_allclose(centres[1], S.CAMERA_POSES[1][0])
    assert [v.path.name for v in camera_views(v2)] == ["cam0", "cam1"]
    # the true masks of both cameras (objects.json is the video folder's) see every pair-step camera 0 sees
    from perception.pairs import pair_set
    from perception.perceive import perceive_video

    seen1, seen2 = (perceive_video(v, pair_set())["m1"].notna() for v in (v1, v2))
    assert seen1.any() and (seen2 | ~seen1).all() and seen2.sum() > seen1.sum()
    # pixels count both cameras' masks
    p1, p2 = (pd.read_parquet(v / "poses.parquet") for v in (v1, v2))
    assert (p2["pixels"].to_numpy() >= p1["pixels"].to_numpy()).all() and (p2["pixels"] > p1["pixels"]).any()
    with pytest.raises(QSRKError, match=r"cameras: expected an integer in \[1, 2\], got 3"):
        D.check_params(cameras=3)


def test_the_depth_noise_factor_scales_the_same_noise_draws():
    states = D.simulate_video(1, 0, "A", 1.0, 3.0)
    script, _, states = states
    depth = {}
    for factor in (0.0, 1.0, 2.0):
        renderer = VideoRenderer(96, 72, D.video_rngs(1, 0)[1], depth_noise=factor)
        frame = renderer.render_state(states, 1, script.parts)
        depth[factor] = frame.depth.astype(float) / 1000.0
        exact = frame.exact_depth
    valid = (depth[0.0] > 0) & (depth[1.0] > 0) & (depth[2.0] > 0)
    assert valid.mean() > 0.5
    # noise-free readings are the exact depth in whole millimetres; 2x the factor gives twice the deviation
    np.testing.assert_allclose(depth[0.0][valid], exact[valid], atol=0.0005 + 1e-6)
    dev1, dev2 = depth[1.0][valid] - depth[0.0][valid], depth[2.0][valid] - depth[0.0][valid]
    np.testing.assert_allclose(dev2, 2 * dev1, atol=0.0021)
    assert np.std(dev1) > 0.002  # the default sensor's noise is there (sigma >= 2.4 mm beyond 1 m)
    with pytest.raises(QSRKError, match="depth_noise: expected a factor >= 0"):
        D.check_params(depth_noise=-1.0)
