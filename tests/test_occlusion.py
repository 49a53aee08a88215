"""Occlusion carry-forward (perception.occlusion) and the since_seen columns, on hand-made scenes."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
import pytest

from perception.clouds import CloudOptions
from perception.metrics import pair_rates
from perception.occlusion import (
    CarryOptions,
    carry_backward,
    carry_step,
    check_carry_options,
    initial_carry_state,
    steps_since_seen,
)
from perception.pairs import pair_set
from perception.perceive import PerceptionOptions, camera_views, frame_metrics, perceive_video, tracked_frames
from qsr_kinematics.errors import QSRKError

DT = 0.25
OPT = CarryOptions(moving_speed=0.1, contact_distance=0.05)


def cube(centre, half=0.05, n=4) -> np.ndarray:
    """Points [n^3, 3] on a grid filling a cube of half-width `half` around centre."""
    g = np.linspace(-half, half, n)
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + np.asarray(centre, float)


def run(frames: list[dict[str, np.ndarray]], options: CarryOptions = OPT):
    """carry_step over frames -> (clouds per frame, carried names per frame)."""
    state, outs, carried = initial_carry_state(), [], []
    for k, clouds in enumerate(frames):
        out, c, state = carry_step(state, clouds, k * DT, options)
        outs.append(out)
        carried.append(c)
    return outs, carried


BOX = cube([0.0, 0.0, 0.0])


def test_vanished_untouched_object_is_carried_at_its_last_cloud():
    hand = cube([1.0, 0.0, 0.0])                      # at rest, far away
    frames = [{"box": BOX, "hand": hand}] * 2 + [{"hand": hand}] * 3
    outs, carried = run(frames)
    assert carried == [set(), set(), {"box"}, {"box"}, {"box"}]
    for out in outs[2:]:
        assert out["box"] is BOX                      # the last seen cloud itself, so its centre too
    seen = np.array(["box" in f for f in frames])
    np.testing.assert_array_equal(steps_since_seen(seen), [0, 0, 1, 2, 3])


def test_object_touched_by_a_mover_when_it_vanishes_is_not_carried():
    # the hand moves 0.2 m per frame (0.8 m/s) and touches the box (0.02 m apart) in the box's last seen frame
    hands = [cube([0.52, 0, 0]), cube([0.32, 0, 0]), cube([0.12, 0, 0]), cube([0.32, 0, 0])]
    frames = [{"box": BOX, "hand": hands[k]} for k in range(3)] + [{"hand": hands[3]}]
    outs, carried = run(frames)
    assert "box" not in outs[3] and carried[3] == set()


def test_touch_by_a_resting_object_does_not_stop_carrying():
    # the table touches the box but does not move: the box (in a closed fridge, on a table) stays where it was
    table = cube([0.12, 0, 0])
    frames = [{"box": BOX, "table": table}] * 2 + [{"table": table}] * 2
    _, carried = run(frames)
    assert carried[2:] == [{"box"}, {"box"}]


def test_carrying_stops_when_a_mover_touches_the_carried_cloud_and_stays_stopped():
    far, near = cube([1.0, 0, 0]), cube([0.12, 0, 0])
    hands = [far, far, far, cube([0.5, 0, 0]), near, far, far]
    frames = [{"box": BOX, "hand": hands[0]}, {"box": BOX, "hand": hands[1]}] + [{"hand": h} for h in hands[2:]]
    outs, carried = run(frames)
    assert carried == [set(), set(), {"box"}, {"box"}, set(), set(), set()]
    assert all("box" not in out for out in outs[4:])   # once touched by a mover it may have been taken away
    # seen again: measured again, and carried again after a calm frame
    outs, carried = run(frames + [{"box": BOX, "hand": far}, {"box": BOX, "hand": far}, {"hand": far}])
    assert carried[-1] == {"box"}


def test_an_object_moving_when_it_vanishes_is_not_carried():
    frames = [{"box": cube([0.0, 0, 0])}, {"box": cube([0.2, 0, 0])}, {}]     # 0.8 m/s, then gone
    outs, _ = run(frames)
    assert outs[2] == {}


def test_an_object_whose_speed_is_unknown_counts_as_moving():
    # the hand reappears next to the carried box: no previous centre, so it may be reaching in
    frames = [{"box": BOX}, {"box": BOX}, {}, {"hand": cube([0.12, 0, 0])}]
    outs, carried = run(frames)
    assert carried[2] == {"box"} and "box" not in outs[3]


def test_agents_are_never_carried():
    # a hand pausing, then hidden: it moves on its own, so where it paused says little about where it is
    frames = [{"box": BOX, "hand": cube([1.0, 0, 0])}] * 2 + [{}]
    state = initial_carry_state()
    for k, clouds in enumerate(frames):
        out, carried, state = carry_step(state, clouds, k * DT, OPT, agents={"hand"})
    assert carried == {"box"} and set(out) == {"box"}


def test_an_attached_part_is_carried_with_its_body():
    # the hand rests 0.3 m beside the human, then is hidden while the human walks 0.05 m per frame: it is
    # measured at its last cloud moved with the human's centre; hidden together with the human, it has none
    human = [cube([0.05 * k, 0, 0], half=0.2) for k in range(6)]
    hand = cube([0.3, 0, 0])
    frames = [{"human": human[0], "hand": hand}, {"human": human[1]}, {"human": human[2]}, {}, {"human": human[4]},
              {"human": human[5], "hand": hand + [0.3, 0, 0]}]
    state, outs, carried = initial_carry_state(), [], []
    for k, clouds in enumerate(frames):
        out, c, state = carry_step(state, clouds, k * DT, OPT, agents={"hand", "human"},
                                   attached={"hand": "human"})
        outs.append(out)
        carried.append(c)
    assert carried == [set(), {"hand"}, {"hand"}, set(), {"hand"}, set()]
    for k in (1, 2, 4):
        np.testing.assert_allclose(outs[k]["hand"], hand + [0.05 * k, 0, 0], atol=1e-12)
    assert "hand" not in outs[3]
    # seen again: the new cloud and the body's new centre are the anchor from then on
    out, c, _ = carry_step(state, {"human": cube([0.4, 0, 0], half=0.2)}, 6 * DT, OPT, agents={"hand", "human"},
                           attached={"hand": "human"})
    np.testing.assert_allclose(out["hand"], hand + [0.3 + 0.15, 0, 0], atol=1e-12)
    # a part last seen while its body was not has no anchor: nothing to carry
    state = initial_carry_state()
    for k, clouds in enumerate([{"hand": hand}, {"human": human[1]}]):
        out, c, state = carry_step(state, clouds, k * DT, OPT, agents={"hand", "human"}, attached={"hand": "human"})
    assert c == set() and "hand" not in out
    with pytest.raises(QSRKError, match=r"carry attached: expected a tuple of \(part class, body class\) pairs"):
        check_carry_options(CarryOptions(attached=(("hand", "hand"),)))
    with pytest.raises(QSRKError, match="carry attached"):
        check_carry_options(CarryOptions(attached=("hand", "human")))


def test_an_attached_part_carried_both_ways_interpolates_its_offset_from_the_body():
    """Offline (backward), a hidden part carried with its body from both sides is at the body's centre plus its
    offset interpolated in time between the last and the next sighting; forward only, at the last offset."""
    from perception.perceive import metric_tracks

    times = np.arange(6) * DT
    body = [np.array([0.1 * k, 0.0, 0.0]) for k in range(6)]                # the human walks 0.4 m/s
    offsets = {0: np.array([0.3, 0.0, 0.0]), 5: np.array([0.3, 0.4, 0.0])}   # the hand seen at frames 0 and 5
    box = cube([2.0, 0.0, 0.0])
    frames = [{"human": cube(body[k], half=0.2), "box": box} for k in range(6)]
    for k, off in offsets.items():
        frames[k]["hand"] = cube(body[k] + off)
    pairs = pair_set([("hand", "box"), ("human", "box")])
    attach = OPT._replace(attached=(("hand", "human"),))

    def hand_to_box(options):
        df = metric_tracks(frames, times, pairs, PerceptionOptions(carry=options), "v")
        return df[df["subject"] == "hand"]["m2"].to_numpy()

    both_ways, forward = hand_to_box(attach._replace(backward=True)), hand_to_box(attach)
    # a class the pairs do not name, or two bodies to follow: an error naming them, not a silent no-op
    from perception.perceive import attached_objects

    with pytest.raises(QSRKError, match=r"carry attached \(hand, person\): no object of class 'person' in the "
                                        r"pairs \(their classes: \['box', 'hand', 'human'\]\)"):
        attached_objects(pairs, OPT._replace(attached=(("hand", "person"),)))
    two = pair_set([("hand", "box"), ("left", "box"), ("right", "box")],
                   objects={"hand": "hand", "box": "box", "left": "human", "right": "human"})
    with pytest.raises(QSRKError, match=r"expected one object of class 'human' to follow, the pairs have 2"):
        attached_objects(two, attach)
    assert attached_objects(pairs, attach) == {"hand": "human"} and attached_objects(pairs, None) == {}
    for k, (back, ahead) in enumerate(zip(both_ways, forward, strict=True)):
        w = k / 5
        between = body[k] + (1 - w) * offsets[0] + w * offsets[5]
        assert back == pytest.approx(np.linalg.norm(np.array([2.0, 0, 0]) - between), abs=1e-9)
        last = offsets[0] if k < 5 else offsets[5]
        assert ahead == pytest.approx(np.linalg.norm(np.array([2.0, 0, 0]) - body[k] - last), abs=1e-9)


def test_fixtures_never_count_as_moving():
    # a refrigerator whose door swings open touches the box inside it;
    # the box then vanishes (the camera's view of it is blocked): as a fixture's door, the swing moves nothing
    # (a wall 0.02 m from the box, a door that swings away from it: its centroid moves 0.6 m/s)
    fridge = [np.concatenate([cube([0.12, 0, 0]), cube([0.5 + 0.3 * k, 0, 0])]) for k in range(4)]
    frames = [{"box": BOX, "fridge": fridge[0]}, {"box": BOX, "fridge": fridge[1]}, {"fridge": fridge[2]},
              {"fridge": fridge[3]}]

    def carried(fixtures):
        state, out = initial_carry_state(), []
        for k, clouds in enumerate(frames):
            _, c, state = carry_step(state, clouds, k * DT, OPT, fixtures=fixtures)
            out.append(c)
        return out

    assert carried(()) == [set()] * 4
    assert carried({"fridge"}) == [set(), set(), {"box"}, {"box"}]
    with pytest.raises(QSRKError, match=r"carry fixtures: expected a tuple of class names, got \['fridge'\]"):
        check_carry_options(CarryOptions(fixtures=["fridge"]))


def test_never_seen_stays_missing_and_state_is_not_modified():
    state = initial_carry_state()
    out, carried, nxt = carry_step(state, {"box": BOX}, 0.0, OPT)
    assert state == initial_carry_state() and set(nxt.memory) == {"box"} and out == {"box": BOX}
    # seen in one frame only: its speed is unknown, so it may be moving and is not carried
    assert carry_step(nxt, {}, 0.25, OPT)[0] == {}
    out, carried, nxt = carry_step(nxt, {"box": BOX}, 0.25, OPT)
    out, carried, _ = carry_step(nxt, {}, 0.5, OPT)
    assert "cup" not in out and carried == {"box"}
    assert np.isnan(steps_since_seen(np.array([False, False, True, False]))[:2]).all()
    np.testing.assert_array_equal(steps_since_seen(np.array([False, False, True, False]))[2:], [0, 1])
    with pytest.raises(QSRKError, match="carry t: expected a time after the previous frame's 0.25, got 0.25"):
        carry_step(nxt, {}, 0.25, OPT)
    with pytest.raises(QSRKError, match="carry moving_speed: expected a finite number >= 0, got -1"):
        check_carry_options(CarryOptions(moving_speed=-1))
    with pytest.raises(QSRKError, match="carry contact_distance: expected a finite number >= 0, got nan"):
        check_carry_options(CarryOptions(contact_distance=float("nan")))


def test_carry_backward_is_carry_forward_on_the_reversed_frames():
    hand_far, hand_near = cube([1.0, 0, 0]), cube([0.12, 0, 0])
    # the box is first seen at frame 3 and stays; the hand moves next to its place at frame 1 (0.02 m apart)
    frames = [{"hand": hand_far}, {"hand": hand_near}, {"hand": hand_far}, {"hand": hand_far},
              {"box": BOX, "hand": hand_far}, {"box": BOX, "hand": hand_far}]
    times = [k * DT for k in range(len(frames))]
    back = carry_backward(frames, times, OPT, agents={"hand"})
    assert [set(b) for b in back] == [set(), set(), {"box"}, {"box"}, set(), set()]
    assert back[2]["box"] is BOX and back[3]["box"] is BOX            # its next seen cloud itself
    # the same rule on the frames reversed in time: carry_step's carried clouds, frame by frame
    state, forward = initial_carry_state(), []
    for k, clouds in enumerate(frames[::-1]):
        out, carried, state = carry_step(state, clouds, k * DT, OPT, agents={"hand"})
        forward.append({n: out[n] for n in carried})
    assert [set(f) for f in forward[::-1]] == [set(b) for b in back]
    # agents are not carried back either; a box first seen moving is not carried back
    assert carry_backward([{}, {"hand": hand_far}, {"hand": hand_far}], [0, DT, 2 * DT], OPT, {"hand"}) == [{}] * 3
    moving = [{}, {"box": cube([0.5, 0, 0])}, {"box": BOX}]
    assert carry_backward(moving, [0, DT, 2 * DT], OPT) == [{}] * 3
    with pytest.raises(QSRKError, match=r"carry_backward: expected one time per frame \(2 frames\), got 1"):
        carry_backward([{}, {}], [0.0], OPT)
    with pytest.raises(QSRKError, match="carry backward: expected True or False, got 1"):
        check_carry_options(CarryOptions(backward=1))


# -- end to end: a hand-made video folder (masks/ read, no segmenter) ----------------------------------------

W, H, PATCH = 64, 48, 8
HAND_U = [50, 50, 50, 50, 50, 34, 18, 34]         # left edge per frame; at 18 it is next to the box (10..17)
BOX_SEEN = [True, True, True, False, False, False, False, False]


def write_handmade(root, order):
    """The frames of HAND_U / BOX_SEEN in the given order (a permutation of their indices) as a masks/ video."""
    for sub in ("rgb", "depth", "masks"):
        (root / sub).mkdir(parents=True)
    (root / "camera.json").write_text(json.dumps({"fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5, "fps": 4.0,
                                                  "depth_scale": 1000, "camera_to_world": np.eye(4).tolist()}))
    (root / "objects.json").write_text(json.dumps({"instances": [{"id": 1, "name": "box"}, {"id": 2, "name": "hand"},
                                                                 {"id": 3, "name": "cup"}]}))
    for k, j in enumerate(order):
        ids = np.zeros((H, W), np.uint8)
        if BOX_SEEN[j]:
            ids[20:20 + PATCH, 10:10 + PATCH] = 1
        ids[20:20 + PATCH, HAND_U[j]:HAND_U[j] + PATCH] = 2
        depth = np.where(ids > 0, 2000, 0).astype(np.uint16)
        cv2.imwrite(str(root / "rgb" / f"{k:06d}.png"), np.zeros((H, W, 3), np.uint8))
        cv2.imwrite(str(root / "depth" / f"{k:06d}.png"), depth)
        cv2.imwrite(str(root / "masks" / f"{k:06d}.png"), ids)
    return root


@pytest.fixture(scope="module")
def handmade_video(tmp_path_factory):
    """8 frames at 4 Hz, camera at the world origin looking along +z, everything 2 m deep (1 px = 4 cm):
    a box seen in frames 0-2 then hidden, a hand at rest that moves in at frame 5, touches where the box was at
    frame 6 and leaves; a cup declared but never seen."""
    return write_handmade(tmp_path_factory.mktemp("occl") / "handmade", range(len(HAND_U)))


@pytest.fixture(scope="module")
def reversed_video(tmp_path_factory):
    """handmade_video played backwards: the box is hidden until frame 5 (seen 5-7), the moving hand touches its
    place at frame 1."""
    return write_handmade(tmp_path_factory.mktemp("occl") / "reversed", range(len(HAND_U) - 1, -1, -1))


PAIRS = [("hand", "box"), ("cup", "box")]
CLOUDS = CloudOptions(erode_px=0, outliers="none")   # keep the patches' exact geometry


def table(video, carry):
    return perceive_video(video, pair_set(PAIRS), options=PerceptionOptions(clouds=CLOUDS, carry=carry))


def test_carry_forward_end_to_end(handmade_video):
    off, on = table(handmade_video, None), table(handmade_video, OPT)
    hb = on[on["subject"] == "hand"].set_index("frame")
    assert hb["since_seen_object"].tolist() == [0, 0, 0, 1, 2, 3, 4, 5]
    assert hb["since_seen_subject"].tolist() == [0] * 8
    # frames 3-5 carried: the box where it was last seen; the hand at rest, so nothing changes until it moves
    m = hb[["m1", "m2", "m3", "m4", "m5"]]
    np.testing.assert_allclose(m.loc[[3, 4], ["m1", "m2"]].to_numpy(), m.loc[[2, 2], ["m1", "m2"]].to_numpy())
    np.testing.assert_allclose(m.loc[[3, 4], ["m3", "m4", "m5"]].to_numpy(), 0.0, atol=1e-12)
    assert m.loc[5, "m2"] == pytest.approx(m.loc[4, "m2"] - 16 * 0.04)          # the hand moved 16 px
    assert m.loc[5, "m3"] == pytest.approx(-16 * 0.04 / DT)                      # rates on the carried centre
    assert m.loc[5, "m4"] == pytest.approx(0.0, abs=1e-12)                       # the box held still
    # frame 6: the moving hand touches the carried box -> NaN from then on, like today (m5, the hand's motion
    # with the box held at k - 1, needs only the box's previous centre: the core's convention, as without carrying)
    assert m.loc[[6, 7], ["m1", "m2", "m3", "m4"]].isna().all().all() and np.isnan(m.loc[7, "m5"])
    assert m.loc[6, "m5"] == pytest.approx(-16 * 0.04 / DT)
    # without the option: NaN as soon as the box is hidden (but m5 there, as above); seen frames identical
    hb_off = off[off["subject"] == "hand"].set_index("frame")
    assert hb_off.loc[3:, ["m1", "m2", "m3", "m4"]].isna().all().all() and hb_off.loc[4:, "m5"].isna().all()
    assert hb_off.loc[3, "m5"] == 0.0
    pd.testing.assert_frame_equal(off[off["frame"] <= 2], on[on["frame"] <= 2])
    pd.testing.assert_frame_equal(off[["since_seen_subject", "since_seen_object"]],
                                  on[["since_seen_subject", "since_seen_object"]])
    # the cup is never seen: nothing to carry
    cb = on[on["subject"] == "cup"]
    assert cb["m1"].isna().all() and cb["since_seen_subject"].isna().all()


def test_carry_both_ways_end_to_end(handmade_video, reversed_video):
    """Played backwards, the box is carried back from its first sighting exactly as it is carried forward from
    its last one in the original: the same m1 and m2 at the mirrored frames; forward carrying alone gives it none."""
    both = OPT._replace(backward=True)
    original = table(handmade_video, OPT).query("subject == 'hand'").set_index("frame")
    back = table(reversed_video, both).query("subject == 'hand'").set_index("frame")
    forward_only = table(reversed_video, OPT).query("subject == 'hand'").set_index("frame")
    mirrored = original.loc[::-1, ["m1", "m2"]].to_numpy()
    np.testing.assert_allclose(back[["m1", "m2"]].to_numpy(), mirrored, rtol=1e-12)
    assert back.loc[[2, 3, 4], "m1"].notna().all() and back.loc[[0, 1], "m1"].isna().all()
    assert forward_only.loc[:4, "m1"].isna().all()
    # rates on the carried centre: none at frame 2 (no box at frame 1), then the hand's own motion alone (it
    # moves 16 px away at frame 3, then rests)
    assert np.isnan(back.loc[2, "m3"]) and back.loc[3, "m3"] == pytest.approx(16 * 0.04 / DT)
    assert back.loc[4, ["m3", "m4"]].abs().max() < 1e-12
    # visibility and the since_seen columns say what was seen, with or without carrying
    pd.testing.assert_frame_equal(back[["since_seen_object", "visibility"]],
                                  forward_only[["since_seen_object", "visibility"]])
    # nothing to carry back in the original (the box is never seen after frame 2): the same as forward only
    pd.testing.assert_frame_equal(table(handmade_video, both), table(handmade_video, OPT))


def test_default_is_todays_output(handmade_video):
    """Without the option the metrics are those of the per-frame pipeline (frame_metrics, then pair_rates),
    and the only new columns are the two since_seen ones."""
    pairs = pair_set(PAIRS)
    options = PerceptionOptions(clouds=CLOUDS)
    df = perceive_video(handmade_video, pairs, options=options)
    views = camera_views(handmade_video)
    T, times = len(views[0]), views[0].times
    m1 = np.full((T, len(PAIRS)), np.nan)
    centres = {n: np.full((T, 3), np.nan) for n in pairs.names}
    for k, frame in enumerate(tracked_frames(views, pairs.objects)):
        m1[k], seen = frame_metrics(views, frame, pairs, options)
        for n, c in seen.items():
            centres[n][k] = c
    rates = np.stack([pair_rates(times, centres[s], centres[o]) for s, o in PAIRS], axis=1)
    np.testing.assert_array_equal(df["m1"].to_numpy(), m1.reshape(-1))
    for i in range(4):
        np.testing.assert_array_equal(df[f"m{i + 2}"].to_numpy(), rates[:, :, i].reshape(-1))
    assert list(df.columns) == ["sequence", "frame", "t", "subject", "object", "m1", "m2", "m3", "m4", "m5",
                                "since_seen_subject", "since_seen_object", "visibility"]
    seen = (df["since_seen_subject"] == 0) & (df["since_seen_object"] == 0)
    never = df["since_seen_subject"].isna() | df["since_seen_object"].isna()
    assert (df["visibility"] == np.where(never, "never_seen", np.where(seen, "seen", "unseen"))).all()


def test_cli_carry_occluded_and_extra_columns_pass_fit_and_filter(handmade_video, reversed_video, tmp_path, capsys):
    from qsr_kinematics.cli import main
    from qsr_kinematics.tracks import read_tracks

    pairs = tmp_path / "pairs.json"
    pairs.write_text(json.dumps({"pairs": [list(p) for p in PAIRS]}))
    out = tmp_path / "t.csv"
    args = ["perceive", str(handmade_video), "--masks", "--pairs", str(pairs), "--erode", "0", "--outliers", "none",
            "--no-progress", "--out", str(out)]
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["unseen_share"] == pytest.approx(13 / 16)
    assert read_tracks(out).query("subject == 'hand'")["m1"].isna().sum() == 5
    assert main([*args, "--carry-occluded"]) == 0
    capsys.readouterr()
    carried = read_tracks(out)           # the validator accepts the extra numeric columns
    assert carried.query("subject == 'hand'")["m1"].isna().sum() == 2
    assert main([*args, "--carry-speed", "0.2"]) == 2
    assert ("--carry-speed / --carry-contact / --carry-agents / --carry-fixtures / --carry-attached / "
            "--carry-backward: they tune --carry-occluded") in capsys.readouterr().err
    assert main([*args, "--carry-backward"]) == 2
    capsys.readouterr()
    assert main([*args, "--carry-occluded", "--carry-fixtures", "nothing,box"]) == 0   # the hand still moves
    capsys.readouterr()
    assert read_tracks(out).query("subject == 'hand'")["m1"].isna().sum() == 2
    assert main([*args, "--carry-occluded", "--carry-agents", "box"]) == 0       # the box now moves on its own
    capsys.readouterr()
    assert read_tracks(out).query("subject == 'hand'")["m1"].isna().sum() == 5
    # the box attached to the hand: measured wherever the hand is seen and the box was seen before
    assert main([*args, "--carry-occluded", "--carry-agents", "", "--carry-attached", "box:hand"]) == 0
    capsys.readouterr()
    attached = read_tracks(out).query("subject == 'hand'")
    measured = (attached["since_seen_subject"] == 0) & attached["since_seen_object"].notna()
    assert (attached["m1"].notna() == measured).all() and measured.all()   # 8 frames; carrying alone: 6
    assert main([*args, "--carry-occluded", "--carry-attached", "box"]) == 2
    assert "--carry-attached: expected part:body class pairs separated by commas, got 'box'" in capsys.readouterr().err
    assert main([*args, "--carry-occluded", "--carry-contact", "-1"]) == 2
    assert "carry contact_distance: expected a finite number >= 0, got -1.0" in capsys.readouterr().err
    played_back = [str(reversed_video) if a == str(handmade_video) else a for a in args]
    for extra, missing in (([], 5), (["--carry-backward"], 2)):      # the box hidden in frames 0-4
        assert main([*played_back, "--carry-occluded", *extra]) == 0
        capsys.readouterr()
        assert read_tracks(out).query("subject == 'hand'")["m1"].isna().sum() == missing


def test_fit_and_filter_ignore_the_since_seen_columns(handmade_video, tmp_path, capsys):
    from qsr_kinematics.cli import main

    train, plain = tmp_path / "train.csv", tmp_path / "plain.csv"
    assert main(["sample", "--spec", "qsrnet", "--seed", "1", "--sequences", "20", "--steps", "20",
                 "--out", str(plain)]) == 0
    df = pd.read_csv(plain)
    df.assign(since_seen_subject=0.0, since_seen_object=np.where(np.arange(len(df)) % 3, 1.0, np.nan)).to_csv(
        train, index=False)
    perceived = tmp_path / "perceived.csv"
    table(handmade_video, OPT).to_csv(perceived, index=False)
    preds = []
    for tracks in (plain, train):
        model = tmp_path / f"{tracks.stem}.npz"
        assert main(["fit", "--spec", "qsrnet", "--tracks", str(tracks), "--out", str(model)]) == 0
        pred = tmp_path / f"pred_{tracks.stem}.csv"
        assert main(["filter", "--model", str(model), "--tracks", str(perceived), "--out", str(pred)]) == 0
        preds.append(pd.read_csv(pred))
    capsys.readouterr()
    pd.testing.assert_frame_equal(preds[0], preds[1])
    assert len(preds[0]) == 16 and (preds[0]["rcc"].astype(str) != "").all()


def test_a_visibility_preset_filters_the_perceived_table_as_written(handmade_video, tmp_path, capsys):
    from qsr_kinematics.cli import main

    plain, train = tmp_path / "plain.csv", tmp_path / "train.csv"
    assert main(["sample", "--spec", "qsrnet", "--seed", "2", "--sequences", "20", "--steps", "20",
                 "--out", str(plain)]) == 0
    df = pd.read_csv(plain)
    df["visibility"] = np.where(np.arange(len(df)) % 4 == 0, "unseen", "seen")
    df.loc[df["t"] == 0, "visibility"] = "never_seen"
    df.to_csv(train, index=False)
    model = tmp_path / "vis.npz"
    assert main(["fit", "--spec", "qsrnet-calculi-visibility", "--tracks", str(train), "--out", str(model)]) == 0
    perceived = tmp_path / "perceived.csv"
    table(handmade_video, OPT).to_csv(perceived, index=False)  # perceive's table, its visibility column as written
    pred = tmp_path / "pred.csv"
    assert main(["filter", "--model", str(model), "--tracks", str(perceived), "--out", str(pred)]) == 0
    capsys.readouterr()
    out = pd.read_csv(pred)
    assert len(out) == 16 and (out["rcc"].astype(str) != "").all()
    assert main(["filter", "--model", str(model), "--tracks", str(plain), "--out", str(tmp_path / "x.csv")]) == 2
    assert "visibility" in capsys.readouterr().err  # without the column the preset says what it misses
    # so does a fit, CSV or streamed Parquet, before any work (it failed later, on the contact group's
    # "0 complete labelled rows", and a parquet EM would have treated V as hidden)
    pd.read_csv(plain).to_parquet(tmp_path / "plain.parquet", index=False)
    for tracks, method in ((plain, "supervised"), (tmp_path / "plain.parquet", "em")):
        out = tmp_path / f"refused_{method}.npz"
        assert main(["fit", "--spec", "qsrnet-calculi-visibility", "--tracks", str(tracks), "--method", method,
                     "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert f"{tracks}: missing column 'visibility' of the observed variable V" in err and not out.exists()
