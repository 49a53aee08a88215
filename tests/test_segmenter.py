"""The ONNX segmenter runtime: tiny ONNX graphs with known outputs, run through onnxruntime for real.

Each convention gets a graph whose decoded detections are known exactly (boxes, masks at the original pixels,
scores); bad input raises QSRKError naming the file."""

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from perception import segmenter as segmenter_module
from perception.decoders import box_iou, nms
from perception.model_card import card_from_dict, preprocess, save_card
from perception.segmenter import Detection, Segmenter, load_default, select_providers
from qsr_kinematics.errors import QSRKError

FLOAT, INT64 = TensorProto.FLOAT, TensorProto.INT64


def save_graph(path, input_shape, outputs, nodes=(), initializers=(), input_name="image"):
    """An opset-17 model with one float input and the given outputs [(name, elem_type, shape)]."""
    graph = helper.make_graph(
        list(nodes), "g", [helper.make_tensor_value_info(input_name, FLOAT, input_shape)],
        [helper.make_tensor_value_info(n, t, s) for n, t, s in outputs], list(initializers))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def constant_outputs(values, input_name="image"):
    """Nodes giving each array of `values` {name: array} as an output; float ones as c + 0 * sum(input), so
    the input is used."""
    nodes = [helper.make_node("ReduceSum", [input_name], ["s"], keepdims=0),
             helper.make_node("Mul", ["s", "zero"], ["s0"])]
    inits = [numpy_helper.from_array(np.float32(0.0), "zero")]
    outs = []
    for name, arr in values.items():
        inits.append(numpy_helper.from_array(arr, name + "_c"))
        if arr.dtype == np.float32:
            nodes.append(helper.make_node("Add", [name + "_c", "s0"], [name]))
            outs.append((name, FLOAT, list(arr.shape)))
        else:
            nodes.append(helper.make_node("Identity", [name + "_c"], [name]))
            outs.append((name, INT64, list(arr.shape)))
    return nodes, inits, outs


def write_card(path, **fields):
    card = card_from_dict(fields, source=str(path))
    save_card(card, path)
    return path


# ----------------------------------------------------------------------------------------------- class_logits

LOGIT_CLASSES = ["background", "red", "green"]
# logits = W @ (r, g, b) + bias: background 2, red 4 (r - g - b), green 4 (g - r - b); black -> background
# (2 vs 0), pure red -> red (4 vs 2); the red/background margin is +-2 so bilinear boundaries sit midway.
CONV_W = np.array([[0, 0, 0], [4, -4, -4], [-4, 4, -4]], np.float32).reshape(3, 3, 1, 1)
CONV_B = np.array([2, 0, 0], np.float32)


def logits_model(tmp_path, width, height, pool=False, resize="stretch", name="logits"):
    """A 1x1 Conv (then optionally a 2x2 average pool: logits at half the input size), its card beside it."""
    nodes = [helper.make_node("Conv", ["image", "w", "b"], ["conv" if pool else name])]
    if pool:
        nodes.append(helper.make_node("AveragePool", ["conv"], [name], kernel_shape=[2, 2], strides=[2, 2]))
    k = 2 if pool else 1
    path = save_graph(tmp_path / "logits.onnx", [1, 3, height, width],
                      [(name, FLOAT, [1, 3, height // k, width // k])], nodes,
                      [numpy_helper.from_array(CONV_W, "w"), numpy_helper.from_array(CONV_B, "b")])
    write_card(tmp_path / "logits.json", convention="class_logits",
               input={"width": width, "height": height, "resize": resize}, classes=LOGIT_CLASSES,
               background="background", min_area=10, score_threshold=0.5)
    return path


def paint(shape, rects):
    """uint8 RGB image [H, W, 3] black, with rects [(row0, row1, col0, col1, colour)] painted."""
    img = np.zeros((*shape, 3), np.uint8)
    for r0, r1, c0, c1, colour in rects:
        img[r0:r1, c0:c1] = colour
    return img


def rect_mask(shape, r0, r1, c0, c1):
    m = np.zeros(shape, bool)
    m[r0:r1, c0:c1] = True
    return m


RED, GREEN = (255, 0, 0), (0, 255, 0)


def softmax_of(logits, k):
    e = np.exp(logits - logits.max())
    return e[k] / e.sum()


def test_class_logits_components_same_size(tmp_path):
    seg = Segmenter(logits_model(tmp_path, 64, 48))
    # two red blobs (the second one L-shaped through a diagonal-only contact: 8-connected, so one instance),
    # one green blob, and a 2x2 red speck under min_area
    img = paint((48, 64), [(5, 15, 5, 20, RED), (30, 40, 40, 60, RED), (40, 44, 60, 64, RED),
                           (5, 20, 40, 55, GREEN), (44, 46, 2, 4, RED)])
    dets = seg.segment(img)
    assert sorted(d.class_name for d in dets) == ["green", "red", "red"]
    red_a = rect_mask((48, 64), 5, 15, 5, 20)
    red_b = rect_mask((48, 64), 30, 40, 40, 60) | rect_mask((48, 64), 40, 44, 60, 64)
    green = rect_mask((48, 64), 5, 20, 40, 55)
    by_area = {int(d.mask.sum()): d for d in dets}
    np.testing.assert_array_equal(by_area[red_a.sum()].mask, red_a)
    np.testing.assert_array_equal(by_area[red_b.sum()].mask, red_b)
    np.testing.assert_array_equal(by_area[green.sum()].mask, green)
    np.testing.assert_array_equal(by_area[red_b.sum()].box, [40, 30, 64, 44])
    np.testing.assert_array_equal(by_area[green.sum()].box, [40, 5, 55, 20])
    # score = mean softmax over the component; every pixel of a pure blob has the same logits
    p_red = softmax_of(np.array([2.0, 4.0, -4.0]), 1)
    p_green = softmax_of(np.array([2.0, -4.0, 4.0]), 2)
    assert by_area[red_a.sum()].score == pytest.approx(p_red, rel=1e-5)
    assert by_area[green.sum()].score == pytest.approx(p_green, rel=1e-5)
    assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)
    assert all(isinstance(d, Detection) and d.mask.dtype == bool and d.mask.shape == (48, 64) for d in dets)


def test_class_logits_one_per_class_and_thresholds(tmp_path):
    path = logits_model(tmp_path, 64, 48)
    img = paint((48, 64), [(5, 15, 5, 20, RED), (30, 40, 40, 60, RED), (5, 20, 40, 55, GREEN)])
    card = json.loads((tmp_path / "logits.json").read_text())
    one = Segmenter(path, card=write_card(tmp_path / "one.json", **{**card, "instances": "one_per_class"}))
    dets = {d.class_name: d for d in one.segment(img)}
    assert len(one.segment(img)) == 2
    np.testing.assert_array_equal(dets["red"].mask, rect_mask((48, 64), 5, 15, 5, 20)
                                  | rect_mask((48, 64), 30, 40, 40, 60))
    np.testing.assert_array_equal(dets["red"].box, [5, 5, 60, 40])
    # a score threshold above the blobs' softmax (0.88) keeps nothing; min_area above the blob sizes neither
    strict = Segmenter(path, card=write_card(tmp_path / "s.json", **{**card, "score_threshold": 0.9}))
    assert strict.segment(img) == []
    big = Segmenter(path, card=write_card(tmp_path / "a.json", **{**card, "min_area": 201}))
    assert [d.class_name for d in big.segment(img)] == ["green"]  # 225 pixels; the red blobs have 150 and 200


def test_class_logits_touching_blobs_split_per_class(tmp_path):
    # red | green | red side by side form one foreground blob; it splits into the two red and the green parts
    seg = Segmenter(logits_model(tmp_path, 64, 48))
    img = paint((48, 64), [(10, 20, 5, 15, RED), (10, 20, 15, 25, GREEN), (10, 20, 25, 35, RED)])
    dets = sorted(seg.segment(img), key=lambda d: d.box[0])
    assert [d.class_name for d in dets] == ["red", "green", "red"]
    for d, (c0, c1) in zip(dets, [(5, 15), (15, 25), (25, 35)], strict=True):
        np.testing.assert_array_equal(d.mask, rect_mask((48, 64), 10, 20, c0, c1))
        np.testing.assert_array_equal(d.box, [c0, 10, c1, 20])
    # with no background class, the black surroundings are an instance of the class "background" too
    card = json.loads((tmp_path / "logits.json").read_text())
    nobg_card = write_card(tmp_path / "nobg.json", **{**card, "background": None})
    nobg = Segmenter(tmp_path / "logits.onnx", card=nobg_card)
    dets = {d.class_name: d for d in nobg.segment(img)}
    np.testing.assert_array_equal(dets["background"].mask, ~rect_mask((48, 64), 10, 20, 5, 35))


def brute_components(planes, classes, background, min_area, threshold):
    """Reference class_logits decode from the resampled logit planes [C, H, W]: argmax, softmax, per class
    scipy.ndimage.label (8-connected), area and score filters -> sorted [(class, score, mask)]."""
    from scipy import ndimage
    label = planes.argmax(axis=0)
    e = np.exp(planes - planes.max(axis=0))
    prob = (e / e.sum(axis=0)).max(axis=0)
    out = []
    for c, name in enumerate(classes):
        if name == background:
            continue
        comp, n = ndimage.label(label == c, structure=np.ones((3, 3)))
        for k in range(1, n + 1):
            m = comp == k
            if m.sum() >= min_area and prob[m].mean() >= threshold:
                out.append((name, prob[m].mean(), m))
    return sorted(out, key=lambda t: (t[0], np.flatnonzero(t[2])[0]))


def test_class_logits_components_match_brute_force():
    from perception.decoders import class_maps, decode_class_logits, to_image
    rng = np.random.default_rng(7)
    classes = ["bg", "a", "b", "c"]
    card = card_from_dict({"convention": "class_logits", "input": {"width": 32, "height": 24},
                           "classes": classes, "background": "bg", "min_area": 5, "score_threshold": 0.4})
    for _ in range(5):
        # blocky random logits with a background bias: touching and separate regions of several classes
        logits = np.kron(rng.normal(0, 2, (1, 4, 6, 8)), np.ones((1, 1, 4, 4))).astype(np.float32)
        logits[0, 0] += 1.0
        _, resized = preprocess(card, np.zeros((48, 64, 3), np.uint8))
        planes = np.moveaxis(to_image(np.moveaxis(logits[0], 0, -1), resized, (32, 24)), -1, 0)
        label, prob = class_maps(logits[0], resized, (32, 24))
        np.testing.assert_array_equal(label, planes.argmax(axis=0))
        got = sorted(decode_class_logits({"logits": logits}, card, resized),
                     key=lambda d: (d.class_name, np.flatnonzero(d.mask)[0]))
        ref = brute_components(planes, classes, "bg", 5, 0.4)
        assert len(got) == len(ref) > 0
        for d, (name, score, mask) in zip(got, ref, strict=True):
            assert d.class_name == name and d.score == pytest.approx(score, rel=1e-5)
            np.testing.assert_array_equal(d.mask, mask)


def bilinear_reference(logits_chw, resized, input_size):
    """Brute-force per-pixel bilinear sampling of the [C, h, w] logits at each image pixel centre, mapped
    through Resized: input x = sx (u + 1/2) + px, grid x = x w / W_in - 1/2 (edge replicated)."""
    C, h, w = logits_chw.shape
    u = np.arange(resized.image_width) + 0.5
    v = np.arange(resized.image_height) + 0.5
    gx = (resized.scale_x * u + resized.pad_x) * w / input_size[0] - 0.5
    gy = (resized.scale_y * v + resized.pad_y) * h / input_size[1] - 0.5

    def taps(g, n):
        g = np.clip(g, 0, n - 1)
        i0 = np.minimum(np.floor(g).astype(int), n - 2) if n > 1 else np.zeros(g.shape, int)
        return i0, np.minimum(i0 + 1, n - 1), g - i0

    x0, x1, fx = taps(gx, w)
    y0, y1, fy = taps(gy, h)
    L = logits_chw
    top = L[:, y0][:, :, x0] * (1 - fx) + L[:, y0][:, :, x1] * fx
    bot = L[:, y1][:, :, x0] * (1 - fx) + L[:, y1][:, :, x1] * fx
    return top * (1 - fy[:, None]) + bot * fy[:, None]  # [C, H, W]


@pytest.mark.parametrize("resize", ["stretch", "letterbox"])
def test_class_logits_mapping_when_logits_are_smaller(tmp_path, resize):
    # image 160 x 120 -> input 80 x 64 (stretch: 1/2 x 8/15; letterbox: 1/2, padded 2 rows top and bottom)
    # -> logits 40 x 32 after the pool; blobs on a 4-pixel grid
    seg = Segmenter(logits_model(tmp_path, 80, 64, pool=True, resize=resize))
    img = paint((120, 160), [(8, 40, 12, 60, RED), (72, 112, 100, 148, RED), (16, 56, 88, 140, GREEN)])
    dets = seg.segment(img)
    assert sorted(d.class_name for d in dets) == ["green", "red", "red"]
    # brute-force reference: per-pixel bilinear logits through the Resized mapping, argmax
    x, resized = preprocess(seg.card, img)
    logits = seg.raw(img)["logits"][0]
    assert logits.shape == (3, 32, 40)
    ref = bilinear_reference(logits, resized, (80, 64))
    ref_label = ref.argmax(axis=0)
    srt = np.sort(ref, axis=0)
    clear = srt[-1] - srt[-2] > 0.1  # away from ties (OpenCV samples at 1/32 pixel)
    got = np.zeros((120, 160), int)
    for d in dets:
        got[d.mask] = LOGIT_CLASSES.index(d.class_name)
    assert clear.mean() > 0.95
    np.testing.assert_array_equal(got[clear], ref_label[clear])
    # and the masks land on the blobs: each contains the blob shrunk by 4 pixels, lies inside it grown by 4
    blobs = {"red": [(8, 40, 12, 60), (72, 112, 100, 148)], "green": [(16, 56, 88, 140)]}
    for d in dets:
        r0, r1, c0, c1 = min(blobs[d.class_name], key=lambda b: abs(b[0] - d.box[1]) + abs(b[2] - d.box[0]))
        inner = rect_mask((120, 160), r0 + 4, r1 - 4, c0 + 4, c1 - 4)
        outer = rect_mask((120, 160), r0 - 4, r1 + 4, c0 - 4, c1 + 4)
        assert (d.mask >= inner).all() and (d.mask <= outer).all()


# --------------------------------------------------------------------------------------------------- yolo_seg

def yolo_model(tmp_path, classes=("cup", "plate"), dynamic=False):
    """Input 64 x 64 letterboxed, prototypes 16 x 16 (stride 4). Candidates (input pixels, cx cy w h):
    A cup 0.9 box (8, 24)-(40, 40), mask = prototype 0 (columns < 6, i.e. input x < 24);
    B cup 0.8 box (12, 24)-(40, 40): IoU 0.875 with A -> suppressed by NMS;
    C plate 0.7 box (44, 20)-(60, 44), mask = prototype 2 (rows >= 8, i.e. input y >= 32);
    E plate 0.6 box = A's: another class, so A does not suppress it; mask = prototype 1 (everywhere);
    D cup 0.3 box (48, 32)-(56, 40): under the 0.5 threshold."""
    def cand(box, scores, coef):
        x0, y0, x1, y1 = box
        c = np.zeros(32, np.float32)
        c[coef] = 1.0
        return np.concatenate([[(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0], scores, c])

    rows = [cand((8, 24, 40, 40), [0.9, 0.1], 0), cand((12, 24, 40, 40), [0.8, 0.05], 1),
            cand((44, 20, 60, 44), [0.2, 0.7], 2), cand((8, 24, 40, 40), [0.2, 0.6], 1),
            cand((48, 32, 56, 40), [0.3, 0.1], 1)]
    out0 = np.stack(rows, axis=1)[None].astype(np.float32)  # [1, 4 + 2 + 32, 5]
    protos = np.full((1, 32, 16, 16), -8.0, np.float32)
    protos[0, 0, :, :6] = 8.0
    protos[0, 1] = 8.0
    protos[0, 2, 8:, :] = 8.0
    nodes, inits, outs = constant_outputs({"output0": out0, "output1": protos}, "images")
    input_shape = [1, 3, 64, 64]
    if dynamic:  # shapes unknown until run time: reshaped to (their shape + 0 * batch size), batch dynamic
        input_shape[0] = "batch"
        nodes += [helper.make_node("Shape", ["images"], ["in_shape"], end=1),
                  helper.make_node("Mul", ["in_shape", "zero_i"], ["zero_b"])]
        inits.append(numpy_helper.from_array(np.zeros(1, np.int64), "zero_i"))
        for n, _, shape in outs:
            inits.append(numpy_helper.from_array(np.array(shape, np.int64), n + "_shape"))
            nodes[[nd.output[0] for nd in nodes].index(n)].output[0] = n + "_fixed"
            nodes += [helper.make_node("Add", [n + "_shape", "zero_b"], [n + "_target"]),
                      helper.make_node("Reshape", [n + "_fixed", n + "_target"], [n])]
        outs = [(n, t, [None] * len(s)) for n, t, s in outs]
    path = save_graph(tmp_path / "yolo.onnx", input_shape, outs, nodes, inits, input_name="images")
    write_card(tmp_path / "yolo.json", convention="yolo_seg", classes=list(classes),
               input={"name": "images", "width": 64, "height": 64, "resize": "letterbox"},
               score_threshold=0.5, nms_iou=0.5, mask_threshold=0.5)
    return path


def test_yolo_seg_decodes_known_detections_through_the_letterbox(tmp_path):
    seg = Segmenter(yolo_model(tmp_path))
    # image 128 x 64 -> scale 1/2, content 64 x 32 at rows 16..48 of the input: image u = x / (1/2),
    # v = (y - 16) / (1/2)
    dets = seg.segment(np.zeros((64, 128, 3), np.uint8))
    assert [(d.class_name, round(d.score, 6)) for d in dets] == [("cup", 0.9), ("plate", 0.7), ("plate", 0.6)]
    a, c, e = dets
    np.testing.assert_allclose(a.box, [16, 16, 80, 48])
    np.testing.assert_allclose(c.box, [88, 8, 120, 56])
    np.testing.assert_allclose(e.box, [16, 16, 80, 48])
    np.testing.assert_array_equal(a.mask, rect_mask((64, 128), 16, 48, 16, 48))   # x < 24 in input -> u < 48
    np.testing.assert_array_equal(c.mask, rect_mask((64, 128), 32, 56, 88, 120))  # input y >= 32: v >= 32
    np.testing.assert_array_equal(e.mask, rect_mask((64, 128), 16, 48, 16, 80))   # whole box


def test_yolo_seg_dynamic_shapes_and_nameless_pair(tmp_path):
    # dynamic output shapes: the class count can only be checked at run time, and still names the card
    seg = Segmenter(yolo_model(tmp_path, dynamic=True))
    assert all(d is None for o in seg.outputs for d in o.shape)
    assert len(seg.segment(np.zeros((64, 128, 3), np.uint8))) == 3
    wrong = write_card(tmp_path / "three.json", **{**seg.card.to_dict(), "classes": ["cup", "plate", "hand"]})
    seg3 = Segmenter(tmp_path / "yolo.onnx", card=wrong)
    with pytest.raises(QSRKError, match=r"three\.json.*output0 rows 38 = 4 \+ nc \+ 32 with nc = 2"):
        seg3.segment(np.zeros((64, 128, 3), np.uint8))
    raw = seg.raw(np.zeros((64, 128, 3), np.uint8))
    assert raw["output0"].shape == (1, 38, 5) and raw["output1"].shape == (1, 32, 16, 16)


def brute_nms(boxes, scores, classes, iou):
    keep = []
    for i in sorted(range(len(boxes)), key=lambda i: -scores[i]):
        if all(classes[k] != classes[i] or box_iou(boxes[[k]], boxes[[i]])[0, 0] <= iou for k in keep):
            keep.append(i)
    return keep


def test_nms_matches_brute_force():
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 10, (80, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(20, 30, (80, 2))], axis=1)
    scores, classes = rng.permutation(80) / 80.0, rng.integers(0, 3, 80)
    for iou in (0.2, 0.5, 0.8):
        kept = nms(boxes, scores, classes, iou)
        assert list(kept) == brute_nms(boxes, scores, classes, iou)
        assert 0 < len(kept) < 80


# --------------------------------------------------------------------------------------------------- maskrcnn

MRCNN_CLASSES = ["__background__", "hand", "cup"]


def maskrcnn_model(tmp_path, labels=(1, 2, 1), names=("boxes", "labels", "scores", "masks")):
    """CHW input 60 x 40 (image 120 x 80 stretched by 1/2); three detections, the last under the threshold."""
    boxes = np.array([[5, 10, 25, 20], [30, 4, 50, 30], [0, 0, 10, 10]], np.float32)
    masks = np.zeros((3, 1, 40, 60), np.float32)
    masks[0, 0, 10:20, 5:25] = 1.0
    masks[1, 0, 4:30, 30:50] = 0.9
    masks[1, 0, 4:10, 30:40] = 0.05  # a notch under the mask threshold
    masks[2, 0, 0:10, 0:10] = 1.0
    scores = np.array([0.95, 0.8, 0.3], np.float32)
    values = dict(zip(names, [boxes, np.asarray(labels, np.int64), scores, masks], strict=True))
    nodes, inits, outs = constant_outputs(dict(reversed(values.items())))  # output order must not matter
    path = save_graph(tmp_path / "mrcnn.onnx", [3, 40, 60], outs, nodes, inits)
    write_card(tmp_path / "mrcnn.json", convention="maskrcnn", classes=MRCNN_CLASSES,
               background="__background__", input={"width": 60, "height": 40, "layout": "CHW"},
               score_threshold=0.5)
    return path


@pytest.mark.parametrize("names", [("boxes", "labels", "scores", "masks"), ("o1", "o2", "o3", "o4")])
def test_maskrcnn_known_detections(tmp_path, names):
    seg = Segmenter(maskrcnn_model(tmp_path, names=names))
    dets = seg.segment(np.zeros((80, 120, 3), np.uint8))
    assert [(d.class_name, round(d.score, 6)) for d in dets] == [("hand", 0.95), ("cup", 0.8)]
    np.testing.assert_allclose(dets[0].box, [10, 20, 50, 40])
    np.testing.assert_allclose(dets[1].box, [60, 8, 100, 60])
    np.testing.assert_array_equal(dets[0].mask, rect_mask((80, 120), 20, 40, 10, 50))
    cup = rect_mask((80, 120), 8, 60, 60, 100) & ~rect_mask((80, 120), 8, 20, 60, 80)
    np.testing.assert_array_equal(dets[1].mask, cup)


def test_maskrcnn_label_outside_classes_names_the_card(tmp_path):
    seg = Segmenter(maskrcnn_model(tmp_path, labels=(1, 7, 1)))
    with pytest.raises(QSRKError, match=r"mrcnn\.json.*label 7, outside the card's 3 classes"):
        seg.segment(np.zeros((80, 120, 3), np.uint8))


# -------------------------------------------------------------------------------------------------- bad input

def test_missing_unreadable_and_folder_models_name_the_file(tmp_path):
    card = card_from_dict({"convention": "class_logits", "input": {"width": 8, "height": 8},
                           "classes": ["a"]})
    with pytest.raises(QSRKError, match=r"nope\.onnx: ONNX model not found"):
        Segmenter(tmp_path / "nope.onnx", card=card)
    (tmp_path / "bad.onnx").write_bytes(b"this is not a protobuf \x00\xff" * 10)
    with pytest.raises(QSRKError, match=r"bad\.onnx: cannot load the ONNX model"):
        Segmenter(tmp_path / "bad.onnx", card=card)
    (tmp_path / "dir.onnx").mkdir()
    with pytest.raises(QSRKError, match=r"dir\.onnx: ONNX model is a folder"):
        Segmenter(tmp_path / "dir.onnx", card=card)
    # no card beside the model
    path = logits_model(tmp_path, 16, 16)
    (tmp_path / "logits.json").unlink()
    with pytest.raises(QSRKError, match=r"logits\.json: model card not found"):
        Segmenter(path)


def test_outputs_matching_no_convention_list_found_and_expected(tmp_path):
    nodes, inits, outs = constant_outputs({"feat": np.zeros((1, 10), np.float32)})
    path = save_graph(tmp_path / "feat.onnx", [1, 3, 16, 16], outs, nodes, inits)
    card = write_card(tmp_path / "feat.json", convention="class_logits", input={"width": 16, "height": 16},
                      classes=["a"])
    with pytest.raises(QSRKError) as err:
        Segmenter(path, card=card)
    msg = str(err.value)
    assert msg.startswith(str(path)) and "feat [1, 10] float" in msg
    assert "match none of the conventions" in msg
    assert all(f"{c}: " in msg for c in ("class_logits", "yolo_seg", "maskrcnn"))
    # a YOLO model under a maskrcnn card: the message says which convention the outputs do fit
    yolo = yolo_model(tmp_path)
    card = write_card(tmp_path / "m.json", convention="maskrcnn", classes=["cup", "plate"],
                      input={"name": "images", "width": 64, "height": 64, "layout": "NCHW"})
    with pytest.raises(QSRKError, match=r"yolo\.onnx: outputs \[output0 \[1, 38, 5\] float.*fit the yolo_se"):
        Segmenter(yolo, card=card)


def test_card_class_count_mismatch_names_the_card(tmp_path):
    path = logits_model(tmp_path, 16, 16)
    card = write_card(tmp_path / "four.json", convention="class_logits", input={"width": 16, "height": 16},
                      classes=["background", "red", "green", "blue"])
    with pytest.raises(QSRKError, match=r"four\.json: classes: the model .*logits\.onnx outputs 3 class"):
        Segmenter(path, card=card)
    yolo = yolo_model(tmp_path)
    card = write_card(tmp_path / "y.json", **{**Segmenter(yolo).card.to_dict(), "classes": ["cup"]})
    with pytest.raises(QSRKError, match=r"y\.json: classes: .*rows 38 = 4 \+ nc \+ 32 with nc = 2.*1 class"):
        Segmenter(yolo, card=card)


def test_card_input_against_the_model_names_the_card(tmp_path):
    path = logits_model(tmp_path, 16, 16)
    card = write_card(tmp_path / "w.json", convention="class_logits", input={"width": 32, "height": 16},
                      classes=LOGIT_CLASSES)
    with pytest.raises(QSRKError, match=r"w\.json: input\.width: the card says 32, the model .* expects 16"):
        Segmenter(path, card=card)
    card = write_card(tmp_path / "d.json", convention="class_logits", classes=LOGIT_CLASSES,
                      input={"width": 16, "height": 16, "channels": ["r", "g", "b", "depth"],
                             "mean": [0, 0, 0, 0], "std": [1, 1, 1, 1]})
    with pytest.raises(QSRKError, match=r"d\.json: input\.channels \(count\): the card says 4.* expects 3"):
        Segmenter(path, card=card)
    card = write_card(tmp_path / "n.json", convention="class_logits", classes=LOGIT_CLASSES,
                      input={"name": "rgb", "width": 16, "height": 16})
    with pytest.raises(QSRKError, match=r"n\.json: input\.name: the model .* has inputs \['image'\], not"):
        Segmenter(path, card=card)


def test_depth_and_rgb_of_different_sizes_name_the_frame_file(tmp_path):
    # a 4-channel (RGB-D) model: the Conv weights ignore depth
    w = np.concatenate([CONV_W, np.zeros((3, 1, 1, 1), np.float32)], axis=1)
    path = save_graph(tmp_path / "rgbd.onnx", [1, 4, 16, 16], [("logits", FLOAT, [1, 3, 16, 16])],
                      [helper.make_node("Conv", ["image", "w", "b"], ["logits"])],
                      [numpy_helper.from_array(w, "w"), numpy_helper.from_array(CONV_B, "b")])
    write_card(tmp_path / "rgbd.json", convention="class_logits", classes=LOGIT_CLASSES,
               background="background", min_area=1,
               input={"width": 16, "height": 16, "channels": ["r", "g", "b", "depth"],
                      "mean": [0, 0, 0, 0], "std": [1, 1, 1, 1]})
    seg = Segmenter(path)
    rgb = paint((32, 32), [(0, 16, 0, 16, RED)])
    with pytest.raises(QSRKError, match=r"clip/rgb/000\.png: depth and RGB sizes differ: depth 16 x 24, RGB"):
        seg.segment(rgb, np.ones((24, 16), np.float32), source="clip/rgb/000.png")
    with pytest.raises(QSRKError, match=r"clip/rgb/000\.png: the model .*rgbd\.json.* needs a depth image"):
        seg.segment(rgb, None, source="clip/rgb/000.png")
    dets = seg.segment(rgb, np.ones((32, 32), np.float32))
    assert [d.class_name for d in dets] == ["red"]
    np.testing.assert_array_equal(dets[0].mask, rect_mask((32, 32), 0, 16, 0, 16))


# ----------------------------------------------------------------------------------------- providers, default

def test_providers():
    avail = ["AzureExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    assert select_providers(None, avail) == ["CPUExecutionProvider"]
    assert select_providers("auto", avail) == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    assert select_providers("auto", ["CPUExecutionProvider"]) == ["CPUExecutionProvider"]
    assert select_providers([("CUDAExecutionProvider", {"device_id": 0})], avail) == [
        ("CUDAExecutionProvider", {"device_id": 0})]
    with pytest.raises(QSRKError, match="'FooExecutionProvider' is not available"):
        select_providers(["FooExecutionProvider"], avail)
    with pytest.raises(QSRKError, match="providers: expected None, 'auto' or a list"):
        select_providers("cuda", avail)


def test_auto_providers_and_threads_run(tmp_path):
    seg = Segmenter(logits_model(tmp_path, 16, 16), providers="auto", threads=1)
    assert "CPUExecutionProvider" in seg.providers
    assert seg.segment(np.zeros((16, 16, 3), np.uint8)) == []  # all background
    with pytest.raises(QSRKError, match="threads: expected a positive integer"):
        Segmenter(tmp_path / "logits.onnx", threads=0)


def test_default_model_path(tmp_path, monkeypatch):
    monkeypatch.setattr(segmenter_module, "DEFAULT_MODEL", tmp_path / "simkitchen_seg.onnx")
    with pytest.raises(QSRKError, match=r"simkitchen_seg\.onnx: the default segmenter is not there"):
        load_default()
    assert segmenter_module.default_model_path(must_exist=False) == tmp_path / "simkitchen_seg.onnx"
    logits_model(tmp_path, 16, 16)
    (tmp_path / "logits.onnx").rename(tmp_path / "simkitchen_seg.onnx")
    (tmp_path / "logits.json").rename(tmp_path / "simkitchen_seg.json")
    assert load_default(threads=1).card.classes == tuple(LOGIT_CLASSES)


def test_shipped_segmenter_accuracy_on_held_out_frames(tmp_path):
    """The shipped ONNX model on 640 x 480 SimKitchen frames it was not trained on (seed 0; training used seeds
    100 and 200): 6 frames 4 s apart of video 0 of set A and of set B (new shapes), mask IoU per class as
    experiments.perception_eval measures it. Measured: mean 0.880 (A) and 0.874 (B); hand 0.73, the smallest."""
    from experiments.perception_eval import IoUSegmenter
    from experiments.simkitchen.dataset import generate_video
    from perception.video import VideoFolder

    for object_set in ("A", "B"):
        seg = IoUSegmenter(load_default(threads=1))
        out = generate_video(tmp_path, 0, seed=0, object_set=object_set, fps=0.25, duration=24.0)
        video = VideoFolder(tmp_path / out["name"])
        assert len(video) == 6 and video.frame(0)[0].shape == (480, 640, 3)
        for k in range(len(video)):
            seg.segment(*video.frame(k), source=str(video.rgb_files[k]))
        iou = seg.iou()
        assert np.nanmean(list(iou.values())) > 0.8, (object_set, iou)
        assert min(iou.values()) > 0.6, (object_set, iou)  # every class is found, the hand included
        assert min(iou[c] for c in ("refrigerator", "dining_table", "human")) > 0.9, (object_set, iou)
