"""The default segmentation network: a small U-Net over RGB-D, as pure JAX functions over a parameter pytree.

Encoder level l (l = 0 .. L-1, widths w_l): conv3x3 (stride `stem_stride` at l = 0, 2 below) -> ReLU -> conv3x3
-> ReLU. Decoder level l (l = L-2 .. 0): nearest 2x upsampling of the level below, cropped to the skip's size
(odd sizes round up on the way down), concatenated with the skip [up, skip] -> conv3x3 -> ReLU. Head: conv1x1 to
the class logits, at 1 / stem_stride of the input size. No normalisation layers, so the exported graph is the
same arithmetic (perception/onnx_export.py).

Layouts: `apply_segnet` takes and returns NCHW ([B, C, H, W] -> [B, n_classes, h, w]), as the ONNX graph does;
`apply_segnet_nhwc` is the same network in NHWC ([B, H, W, C] -> [B, h, w, n_classes]), which XLA runs faster on
CPU and the training script uses. Convolution weights are HWIO [3, 3, c_in, c_out].
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qsr_kinematics.errors import QSRKError

DEFAULT_WIDTHS = (16, 32, 48, 64, 96)


class Conv(NamedTuple):
    """One convolution: w [k, k, c_in, c_out] (HWIO), b [c_out]; `stride` is static (not a leaf)."""

    w: jax.Array
    b: jax.Array


class SegNetParams(NamedTuple):
    """encoder[l] = (conv_a, conv_b) of level l; decoder[l] = conv after the concat at level l (l = 0 .. L-2);
    head = 1x1 conv to the logits; stem_stride = the first conv's stride (static: a Python int)."""

    encoder: tuple[tuple[Conv, Conv], ...]
    decoder: tuple[Conv, ...]
    head: Conv
    stem_stride: int


# stem_stride is structure, not data: keep it out of the leaves so jax.grad / optax see only arrays.
jax.tree_util.register_pytree_node(
    SegNetParams,
    lambda p: ((p.encoder, p.decoder, p.head), p.stem_stride),
    lambda stride, children: SegNetParams(*children, stem_stride=stride),
)


def init_segnet(key, in_channels: int, n_classes: int, widths=DEFAULT_WIDTHS, stem_stride: int = 2) -> SegNetParams:
    """Random parameters for `len(widths)` levels (>= 1) of widths[l] channels."""
    widths = tuple(int(w) for w in widths)
    if not widths or any(w < 1 for w in widths):
        raise QSRKError(f"widths: expected a non-empty list of positive channel counts, got {widths!r}")
    if stem_stride not in (1, 2):
        raise QSRKError(f"stem_stride: expected 1 or 2, got {stem_stride!r}")
    if in_channels < 1 or n_classes < 1:
        raise QSRKError(f"in_channels, n_classes: expected >= 1, got {in_channels}, {n_classes}")
    shapes, c = [], in_channels  # encoder level by level (conv_a, conv_b), then the decoder, then the head
    for w in widths:
        shapes += [(3, 3, c, w), (3, 3, w, w)]
        c = w
    shapes += [(3, 3, widths[lev + 1] + widths[lev], widths[lev]) for lev in range(len(widths) - 1)]
    shapes.append((1, 1, widths[0], n_classes))
    # one draw for all the weights, sliced: a jax.random call per shape compiles once per shape (slow on CPU)
    z = np.asarray(jax.random.normal(key, (sum(int(np.prod(s)) for s in shapes),), jnp.float32))
    convs, at = [], 0
    for shape in shapes:
        size = int(np.prod(shape))
        std = np.sqrt(2.0 / np.prod(shape[:3]))  # He-normal: variance 2 / fan_in, right for ReLU, no norm layers
        convs.append(Conv(jnp.asarray(z[at:at + size].reshape(shape) * std), jnp.zeros((shape[3],), jnp.float32)))
        at += size
    n = len(widths)
    encoder = tuple((convs[2 * lev], convs[2 * lev + 1]) for lev in range(n))
    head = convs[-1]
    head = Conv(head.w * 0.1, head.b)  # near-uniform class scores at the start
    return SegNetParams(encoder, tuple(convs[2 * n:-1]), head, int(stem_stride))


def conv_nhwc(x: jax.Array, conv: Conv, stride: int = 1) -> jax.Array:
    """x [B, H, W, c_in] -> [B, ceil(H / stride), ceil(W / stride), c_out]; zero padding (k - 1) / 2 each side,
    the same as ONNX Conv pads = [p, p, p, p]."""
    p = (conv.w.shape[0] - 1) // 2
    y = jax.lax.conv_general_dilated(x, conv.w, (stride, stride), ((p, p), (p, p)),
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y + conv.b


def upsample2_nhwc(x: jax.Array, height: int, width: int) -> jax.Array:
    """Nearest 2x upsampling (out[i] = in[floor(i / 2)]) cropped to [height, width]: ONNX Resize
    (nearest, asymmetric, floor) followed by Slice."""
    y = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
    return y[:, :height, :width, :]


def apply_segnet_nhwc(params: SegNetParams, x: jax.Array) -> jax.Array:
    """x [B, H, W, C] float32 -> logits [B, ceil(H / s), ceil(W / s), n_classes], s = params.stem_stride."""
    skips = []
    h = x
    for lev, (a, b) in enumerate(params.encoder):
        h = jax.nn.relu(conv_nhwc(h, a, params.stem_stride if lev == 0 else 2))
        h = jax.nn.relu(conv_nhwc(h, b))
        skips.append(h)
    for lev in range(len(params.decoder) - 1, -1, -1):
        skip = skips[lev]
        up = upsample2_nhwc(h, skip.shape[1], skip.shape[2])
        h = jax.nn.relu(conv_nhwc(jnp.concatenate([up, skip], axis=-1), params.decoder[lev]))
    return conv_nhwc(h, params.head)


def apply_segnet(params: SegNetParams, x: jax.Array) -> jax.Array:
    """x [B, C, H, W] float32 (NCHW, the ONNX input) -> logits [B, n_classes, h, w] (NCHW)."""
    x = jnp.asarray(x, jnp.float32)
    if x.ndim != 4 or x.shape[1] != params.encoder[0][0].w.shape[2]:
        raise QSRKError(f"segnet input: expected [B, {params.encoder[0][0].w.shape[2]}, H, W], got {x.shape}")
    return _apply_nchw(params, x)


@jax.jit
def _apply_nchw(params: SegNetParams, x: jax.Array) -> jax.Array:
    return jnp.transpose(apply_segnet_nhwc(params, jnp.transpose(x, (0, 2, 3, 1))), (0, 3, 1, 2))


def widths_of(params: SegNetParams) -> tuple[int, ...]:
    """The channel widths of each level."""
    return tuple(int(a.w.shape[3]) for a, _ in params.encoder)


def params_to_arrays(params: SegNetParams) -> dict[str, np.ndarray]:
    """Flat name -> array dict (for .npz checkpoints); `params_from_arrays` inverts it."""
    out = {"stem_stride": np.asarray(params.stem_stride)}
    for lev, (a, b) in enumerate(params.encoder):
        for tag, c in (("a", a), ("b", b)):
            out[f"enc{lev}{tag}_w"], out[f"enc{lev}{tag}_b"] = np.asarray(c.w), np.asarray(c.b)
    for lev, c in enumerate(params.decoder):
        out[f"dec{lev}_w"], out[f"dec{lev}_b"] = np.asarray(c.w), np.asarray(c.b)
    out["head_w"], out["head_b"] = np.asarray(params.head.w), np.asarray(params.head.b)
    return out


def params_from_arrays(arrays, source: str = "<arrays>") -> SegNetParams:
    """Inverse of `params_to_arrays` (e.g. an np.load'ed .npz); errors name the source and the missing key."""
    try:
        levels = sum(1 for k in arrays if k.startswith("enc") and k.endswith("a_w"))

        def conv(name):
            return Conv(jnp.asarray(arrays[f"{name}_w"]), jnp.asarray(arrays[f"{name}_b"]))

        encoder = tuple((conv(f"enc{lev}a"), conv(f"enc{lev}b")) for lev in range(levels))
        decoder = tuple(conv(f"dec{lev}") for lev in range(levels - 1))
        return SegNetParams(encoder, decoder, conv("head"), int(arrays["stem_stride"]))
    except KeyError as err:
        raise QSRKError(f"{source}: not a segnet checkpoint: missing array {err}") from None
