"""The default segmenter's network, its ONNX export and its training script (perception/segnet.py,
perception/onnx_export.py, perception/train.py)."""

import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import onnxruntime as ort
import optax
import pytest

from perception import train as T
from perception.model_card import load_card, preprocess
from perception.onnx_export import export_segnet, segnet_graph  # needs onnx: the dev and train extras
from perception.segmenter import Segmenter
from perception.segnet import apply_segnet, init_segnet, params_from_arrays, params_to_arrays
from qsr_kinematics.errors import QSRKError


def _random_biases(params, seed):
    """init_segnet's biases are zero; give every conv a random bias so the export of biases is tested too."""
    rng = np.random.default_rng(seed)
    leaves, tree = jax.tree_util.tree_flatten(params)
    leaves = [jnp.asarray(rng.normal(0, 0.1, leaf.shape), jnp.float32) if leaf.ndim == 1 else leaf
              for leaf in leaves]
    return jax.tree_util.tree_unflatten(tree, leaves)


@pytest.mark.parametrize("widths, stride, c_in, n_classes, height, width", [
    ((4,), 1, 3, 2, 16, 24),                # one level, no decoder
    ((4, 8), 2, 4, 3, 20, 32),
    ((3, 5, 6), 1, 4, 10, 29, 37),          # odd sizes: the upsampled maps are cropped to the skips
    ((4, 6, 8, 8, 12), 2, 4, 10, 45, 51),
])
def test_onnx_matches_apply_segnet(widths, stride, c_in, n_classes, height, width):
    params = _random_biases(init_segnet(jax.random.PRNGKey(len(widths)), c_in, n_classes, widths, stride), 1)
    x = np.random.default_rng(2).standard_normal((1, c_in, height, width)).astype(np.float32)
    ref = np.asarray(apply_segnet(params, x))
    sess = ort.InferenceSession(segnet_graph(params, c_in, height, width).SerializeToString(),
                                providers=["CPUExecutionProvider"])
    (got,) = sess.run(None, {"image": x})
    assert ref.shape == got.shape == (1, n_classes, -(-height // stride), -(-width // stride))
    assert np.max(np.abs(ref - got)) < 1e-4
    assert np.std(ref) > 1e-3  # a real comparison, not of two constant maps


def test_upsample2_linear_is_the_bilinear_resize():
    x = np.random.default_rng(0).standard_normal((2, 7, 9, 5)).astype(np.float32)
    up = np.asarray(jax.jit(lambda v: T.upsample2_linear(T.upsample2_linear(v, 1), 2))(x))
    for b in range(2):
        ref = cv2.resize(x[b], (18, 14), interpolation=cv2.INTER_LINEAR)
        np.testing.assert_allclose(up[b], ref, atol=1e-5)


def test_params_round_trip_and_bad_checkpoint():
    params = _random_biases(init_segnet(jax.random.PRNGKey(0), 4, 3, (4, 8, 8), 2), 0)
    back = params_from_arrays(params_to_arrays(params))
    assert back.stem_stride == 2
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(back), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    arrays = params_to_arrays(params)
    del arrays["head_w"]
    with pytest.raises(QSRKError, match="missing array 'head_w'"):
        params_from_arrays(arrays, source="x.npz")


def test_export_checks_the_card():
    params = init_segnet(jax.random.PRNGKey(0), 4, 3, (4,), 1)
    card = T.make_card((0.5,) * 4, (0.25,) * 4, 32, 24)  # 10 classes, the network has 3
    with pytest.raises(QSRKError, match="the network has 3 outputs, the card names 10"):
        export_segnet(params, card, "unused.onnx")


def test_class_weights_inverse_sqrt_frequency():
    y = np.array([0] * 96 + [1] * 4, np.uint8)  # frequencies 0.96, 0.04, 0
    w = T.class_weights(y, 3, cap=10.0)
    raw = np.array([0.96 ** -0.5, 0.04 ** -0.5])
    raw = raw / (0.96 * raw[0] + 0.04 * raw[1])
    np.testing.assert_allclose(w[:2], raw, rtol=1e-6)
    assert w[2] == 10.0 and np.isclose(0.96 * w[0] + 0.04 * w[1], 1.0)


def test_training_steps_lower_the_loss():
    """A tiny two-class problem (a bright square on dark noise): 30 steps of the real train step lower the loss."""
    rng = np.random.default_rng(0)
    x = rng.normal(-1.0, 0.3, (4, 16, 16, 4)).astype(np.float32)
    y = np.zeros((4, 16, 16), np.uint8)
    for i in range(4):
        r, c = rng.integers(0, 9, 2)
        x[i, r:r + 7, c:c + 7] += 2.0
        y[i, r:r + 7, c:c + 7] = 1
    params = init_segnet(jax.random.PRNGKey(0), 4, 2, (4, 8), 2)
    weights = T.class_weights(y, 2)
    before = float(T.loss_fn(params, jnp.asarray(x), jnp.asarray(y, jnp.int32), jnp.asarray(weights)))
    opt = optax.adam(1e-2)
    state = opt.init(params)
    step = T.make_train_step(opt, weights, (1.0, 1.0, 1.0))
    for k in range(30):
        params, state, _ = step(params, state, jax.random.PRNGKey(k), x, y)
    after = float(T.loss_fn(params, jnp.asarray(x), jnp.asarray(y, jnp.int32), jnp.asarray(weights)))
    assert after < 0.7 * before


def test_crops_keep_inputs_and_labels_aligned():
    x = np.arange(2 * 8 * 12, dtype=np.float32).reshape(2, 8, 12, 1)
    y = (np.arange(2 * 8 * 12) % 251).astype(np.uint8).reshape(2, 8, 12)
    xs, ys = T.crops(np.random.default_rng(3), x, y, [1, 0], (4, 6), 2)
    for j, i in enumerate([1, 0]):
        r0, c0 = np.argwhere(x[i, :, :, 0] == xs[j, 0, 0, 0])[0]
        assert r0 % 2 == 0 and c0 % 2 == 0
        np.testing.assert_array_equal(xs[j, :, :, 0], x[i, r0:r0 + 4, c0:c0 + 6, 0])
        np.testing.assert_array_equal(ys[j], y[i, r0:r0 + 4, c0:c0 + 6])


def test_smoke_end_to_end(tmp_path):
    from experiments.simkitchen.dataset import generate_dataset

    generate_dataset(tmp_path / "data", videos=1, fps=1, duration=3, width=160, height=120, progress=False)
    out = tmp_path / "model" / "seg.onnx"
    assert T.main(["--train", str(tmp_path / "data"), "--val", str(tmp_path / "data"), "--out", str(out),
                   "--smoke"]) == 0
    card = load_card(out.with_suffix(".json"))
    assert card.classes == T.CLASSES and card.convention == "class_logits" and card.input.channels == T.CHANNELS
    extra = json.loads(out.with_suffix(".json").read_text())
    assert set(extra["metrics"]["val_iou"]) == set(T.CLASSES) and 0.0 <= extra["metrics"]["val_mean_iou"] <= 1.0
    assert extra["training"]["epochs"] == 2 and out.with_suffix(".ckpt.npz").is_file()
    # the shipped pair works at run time: preprocess a real frame, run the .onnx, decode to the frame size
    from perception.video import VideoFolder

    video = VideoFolder(next(p for p in (tmp_path / "data").iterdir() if p.is_dir()))
    rgb, depth = video.frame(0)
    x, _ = preprocess(card, rgb, depth)
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    (logits,) = sess.run(None, {card.input.name: x})
    assert logits.shape == (1, 10, card.input.height // 2, card.input.width // 2)
    segments = Segmenter(out).segment(rgb, depth)  # the runtime reads the pair
    assert all(d.class_name in T.CLASSES for d in segments)


def test_bad_training_folder_names_it(tmp_path):
    with pytest.raises(QSRKError, match="no video folders"):
        T.video_folders([tmp_path])
    assert T.main(["--train", str(tmp_path / "nope"), "--val", str(tmp_path), "--out",
                   str(tmp_path / "m.onnx"), "--smoke"]) == 2

