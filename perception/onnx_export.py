"""Export the segnet (perception/segnet.py) to an ONNX graph (opset 17) with onnx.helper: training only.

The graph is the network's arithmetic node for node: Conv (pads [p, p, p, p], weights OIHW = HWIO transposed),
Relu, Resize (nearest, asymmetric, floor: out[i] = in[floor(i / 2)]) then Slice to the skip's size, Concat
[up, skip] on channels. Input card.input.name (or "image") float32 [1, C, H, W] at the card's input size;
one output "logits" [1, n_classes, ceil(H / s), ceil(W / s)], the "class_logits" convention.

onnx is the optional `train` extra: the runtime (perception.segmenter) never imports this module.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from qsr_kinematics.errors import QSRKError

from .model_card import ModelCard
from .segnet import SegNetParams

OPSET = 17


def _ceil_div(n: int, s: int) -> int:
    return -(-n // s)


class _Graph:
    """Accumulates nodes and initialisers; names are generated so every tensor is unique."""

    def __init__(self):
        self.nodes, self.inits, self.count = [], [], 0

    def name(self, base: str) -> str:
        self.count += 1
        return f"{base}_{self.count}"

    def const(self, base: str, value: np.ndarray) -> str:
        n = self.name(base)
        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(value), n))
        return n

    def op(self, op_type: str, inputs: list[str], base: str, **attrs) -> str:
        out = self.name(base)
        self.nodes.append(helper.make_node(op_type, inputs, [out], name=out, **attrs))
        return out

    def conv(self, x: str, conv, stride: int = 1, relu: bool = True, base: str = "conv") -> str:
        w = np.asarray(conv.w, np.float32)  # HWIO -> OIHW
        k = w.shape[0]
        p = (k - 1) // 2
        y = self.op("Conv", [x, self.const(f"{base}_w", w.transpose(3, 2, 0, 1)),
                             self.const(f"{base}_b", np.asarray(conv.b, np.float32))],
                    base, kernel_shape=[k, k], strides=[stride, stride], pads=[p, p, p, p])
        return self.op("Relu", [y], f"{base}_relu") if relu else y


def segnet_graph(params: SegNetParams, in_channels: int, height: int, width: int,
                 input_name: str = "image", output_name: str = "logits") -> onnx.ModelProto:
    """The ONNX model of `apply_segnet(params, x)` for x [1, in_channels, height, width]."""
    if params.encoder[0][0].w.shape[2] != in_channels:
        raise QSRKError(f"segnet export: the network takes {params.encoder[0][0].w.shape[2]} channels, the card "
                        f"says {in_channels}")
    g = _Graph()
    h, sizes = input_name, []
    hh, ww = height, width
    for lev, (a, b) in enumerate(params.encoder):
        stride = params.stem_stride if lev == 0 else 2
        hh, ww = _ceil_div(hh, stride), _ceil_div(ww, stride)
        h = g.conv(h, a, stride, base=f"enc{lev}a")
        h = g.conv(h, b, base=f"enc{lev}b")
        sizes.append((h, hh, ww))
    scales = g.const("up_scales", np.array([1.0, 1.0, 2.0, 2.0], np.float32))
    for lev in range(len(params.decoder) - 1, -1, -1):
        skip, sh, sw = sizes[lev]
        up = g.op("Resize", [h, "", scales], f"up{lev}", mode="nearest",
                  coordinate_transformation_mode="asymmetric", nearest_mode="floor")
        below_h, below_w = sizes[lev + 1][1:]
        if (2 * below_h, 2 * below_w) != (sh, sw):  # odd skip size: crop the upsampled map to it
            up = g.op("Slice", [up, g.const("starts", np.array([0, 0], np.int64)),
                                g.const("ends", np.array([sh, sw], np.int64)),
                                g.const("axes", np.array([2, 3], np.int64))], f"crop{lev}")
        cat = g.op("Concat", [up, skip], f"cat{lev}", axis=1)
        h = g.conv(cat, params.decoder[lev], base=f"dec{lev}")
    logits = g.conv(h, params.head, relu=False, base="head")
    g.nodes.append(helper.make_node("Identity", [logits], [output_name], name="logits_out"))
    n_classes = int(params.head.w.shape[3])
    graph = helper.make_graph(
        g.nodes, "segnet",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, [1, in_channels, height, width])],
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, [1, n_classes, *sizes[0][1:]])],
        initializer=g.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="qsr-kinematics perception.onnx_export")
    model.ir_version = 8  # readable by onnxruntime >= 1.14
    onnx.checker.check_model(model, full_check=True)
    return model


def export_segnet(params: SegNetParams, card: ModelCard, path) -> Path:
    """Write the network as ONNX for the card's input (NCHW, card.input.width x height, its channels) to path."""
    if card.convention != "class_logits" or card.input.layout != "NCHW":
        raise QSRKError(f"{card.source}: segnet export needs convention 'class_logits' and layout 'NCHW', got "
                        f"{card.convention!r} and {card.input.layout!r}")
    n_classes = int(params.head.w.shape[3])
    if n_classes != len(card.classes):
        raise QSRKError(f"{card.source}: classes: the network has {n_classes} outputs, the card names "
                        f"{len(card.classes)} classes")
    model = segnet_graph(params, len(card.input.channels), card.input.height, card.input.width,
                         input_name=card.input.name or "image")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save_model(model, str(path))
    return path
