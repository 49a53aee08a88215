"""The three segmenter output conventions: how to recognise a model's outputs and decode them into instances.

Every decoder is a pure function of the model's raw outputs, the card and the `Resized` record of
`model_card.preprocess`, and returns `Detection`s at the ORIGINAL image size, best score first.

- ``class_logits``: one output [1, C, h, w] of per-class logits (channel order = card.classes); instances are
  the 8-connected components of the per-pixel argmax (or one per class), scored by their mean softmax
  probability.
- ``yolo_seg`` (ultralytics YOLOv8/YOLO11-seg export): ``output0`` [1, 4 + nc + nm, N] = box (cx, cy, w, h) in
  input pixels, nc class probabilities, nm (32) mask coefficients; ``output1`` [1, nm, Hp, Wp] prototypes;
  mask = sigmoid(coefficients @ prototypes), cropped to the box.
- ``maskrcnn`` (torchvision export): boxes [N, 4] (x0, y0, x1, y1) in input pixels, labels [N] int64 (index
  into card.classes), scores [N], masks [N, 1, H, W] probabilities at the input size.

Mapping back to the image: image pixel (u, v) sits at input pixel (scale_x u + pad_x, scale_y v + pad_y)
(`Resized`), and an output grid of size (w, h) covers the input (W_in, H_in) uniformly, so every output map is
sampled once, bilinearly, at the image pixels' centres through one affine map (`image_affine`), which serves
stretch, letterbox and any output stride alike.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from perception.model_card import ModelCard, Resized
from qsr_kinematics.errors import QSRKError


class Detection(NamedTuple):
    """One instance: class name, score in [0, 1], bool mask [H, W], box (x0, y0, x1, y1), original pixels."""

    class_name: str
    score: float
    mask: np.ndarray
    box: np.ndarray


class OutputInfo(NamedTuple):
    """One ONNX output as onnxruntime describes it: dims are ints, or a str/None where dynamic."""

    name: str
    shape: tuple
    dtype: str  # onnxruntime's type string, e.g. "tensor(float)", "tensor(int64)"

    @property
    def rank(self) -> int:
        return len(self.shape)

    def __str__(self) -> str:
        dims = ", ".join(str(d) if isinstance(d, int) else (d or "?") for d in self.shape)
        return f"{self.name} [{dims}] {self.dtype.removeprefix('tensor(').removesuffix(')')}"


EXPECTS = {
    "class_logits": "a single output of rank 4, [1, C, h, w] per-class logits with C = len(classes) "
                    "(or one rank-4 output named logits/out/output among several)",
    "yolo_seg": "output0 [1, 4 + nc + 32, N] and output1 [1, 32, Hp, Wp] (by these names, or exactly two "
                "outputs of ranks 3 and 4)",
    "maskrcnn": "boxes [N, 4], labels [N] int64, scores [N], masks [N, 1, H, W] (by these names, or four "
                "outputs told apart by rank and dtype)",
}
_LOGIT_NAMES = ("logits", "class_logits", "out", "output")
_MASKRCNN_ROLES = ("boxes", "labels", "scores", "masks")


def _is_int(info: OutputInfo) -> bool:
    return "int" in info.dtype


def bind_outputs(convention: str, outputs: list[OutputInfo]) -> dict[str, str] | None:
    """Which output plays which role ({role: output name}) under `convention`, or None if they do not fit.

    Roles: class_logits {"logits"}; yolo_seg {"output0", "output1"}; maskrcnn {"boxes", "labels", "scores",
    "masks"}. Conventional names win; otherwise outputs are told apart by rank (and dtype for labels)."""
    by_name = {o.name: o for o in outputs}
    by_rank: dict[int, list[OutputInfo]] = {}
    for o in outputs:
        by_rank.setdefault(o.rank, []).append(o)
    if convention == "class_logits":
        rank4 = by_rank.get(4, [])
        if len(outputs) == 1 and len(rank4) == 1:
            return {"logits": rank4[0].name}
        named = [o for o in rank4 if o.name in _LOGIT_NAMES]
        return {"logits": named[0].name} if len(named) == 1 else None
    if convention == "yolo_seg":
        if {"output0", "output1"} <= by_name.keys():
            if by_name["output0"].rank == 3 and by_name["output1"].rank == 4:
                return {"output0": "output0", "output1": "output1"}
            return None
        if len(outputs) == 2 and len(by_rank.get(3, [])) == 1 and len(by_rank.get(4, [])) == 1:
            return {"output0": by_rank[3][0].name, "output1": by_rank[4][0].name}
        return None
    if convention == "maskrcnn":
        if set(_MASKRCNN_ROLES) <= by_name.keys():
            ranks = tuple(by_name[r].rank for r in _MASKRCNN_ROLES)
            return {r: r for r in _MASKRCNN_ROLES} if ranks == (2, 1, 1, 4) else None
        if len(outputs) != 4:
            return None
        ints = [o for o in by_rank.get(1, []) if _is_int(o)]
        floats = [o for o in by_rank.get(1, []) if not _is_int(o)]
        if [len(by_rank.get(2, [])), len(by_rank.get(4, [])), len(ints), len(floats)] == [1, 1, 1, 1]:
            return {"boxes": by_rank[2][0].name, "labels": ints[0].name, "scores": floats[0].name,
                    "masks": by_rank[4][0].name}
        return None
    raise ValueError(f"unknown convention {convention!r}")


def check_class_count(card: ModelCard, shapes: dict[str, tuple], model: str) -> None:
    """The card's class count against the output sizes (static shapes at load, actual shapes at run time).

    class_logits: C == len(classes); yolo_seg: rows of output0 == 4 + len(classes) + nm with nm = channels of
    output1; maskrcnn has no class dimension (labels are checked per detection). Dynamic dims are skipped."""
    n = len(card.classes)
    if card.convention == "class_logits":
        c = shapes["logits"][1]
        if isinstance(c, int) and c != n:
            raise QSRKError(f"{card.source}: classes: the model {model} outputs {c} class channels "
                            f"(shape {list(shapes['logits'])}), the card lists {n} classes "
                            f"{list(card.classes)}")
    elif card.convention == "yolo_seg":
        rows, nm = shapes["output0"][1], shapes["output1"][1]
        if isinstance(rows, int) and isinstance(nm, int) and rows != 4 + n + nm:
            raise QSRKError(f"{card.source}: classes: the model {model} has output0 rows {rows} = "
                            f"4 + nc + {nm} with nc = {rows - 4 - nm}, the card lists {n} classes "
                            f"{list(card.classes)}")


# ----------------------------------------------------------------------------------------------- mapping back


def image_affine(grid_size: tuple[int, int], resized: Resized, input_size: tuple[int, int]) -> np.ndarray:
    """The 2 x 3 affine taking image pixel (u, v) to the index of an output grid of grid_size = (w, h) that
    covers the network input of input_size = (W_in, H_in).

    Image pixel centre u + 1/2 is input coordinate sx (u + 1/2) + px (`Resized`), i.e. grid coordinate
    k (sx (u + 1/2) + px) with k = w / W_in, whose index (centres at integers) is that minus 1/2."""
    kx, ky = grid_size[0] / input_size[0], grid_size[1] / input_size[1]
    r = resized
    return np.array([[r.scale_x * kx, 0.0, (0.5 * r.scale_x + r.pad_x) * kx - 0.5],
                     [0.0, r.scale_y * ky, (0.5 * r.scale_y + r.pad_y) * ky - 0.5]])


def _warp(maps: np.ndarray, affine: np.ndarray, resized: Resized) -> np.ndarray:
    """Bilinear samples of maps [h, w(, K <= 512)] at the image pixels (edges replicated; OpenCV interpolates
    at 1/32 of a grid pixel)."""
    return cv2.warpAffine(maps, affine, (resized.image_width, resized.image_height),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)


def to_image(maps: np.ndarray, resized: Resized, input_size: tuple[int, int]) -> np.ndarray:
    """Output maps [h, w] or [h, w, K] (float32) on a grid covering the network input -> [H, W(, K)] at the
    image size, sampled bilinearly at the image pixel centres through `image_affine`."""
    maps = np.ascontiguousarray(maps, dtype=np.float32)
    M = image_affine((maps.shape[1], maps.shape[0]), resized, input_size)
    k = maps.shape[2] if maps.ndim == 3 else 1
    if maps.ndim == 2 or k <= 512:  # 512 = OpenCV's channel limit (CV_CN_MAX)
        return _warp(maps, M, resized).reshape(resized.image_height, resized.image_width, *maps.shape[2:])
    return np.concatenate([_warp(np.ascontiguousarray(maps[:, :, i:i + 512]), M, resized)
                           .reshape(resized.image_height, resized.image_width, -1) for i in range(0, k, 512)],
                          axis=2)


def mask_to_image(prob: np.ndarray, resized: Resized, input_size: tuple[int, int], threshold: float,
                  box: np.ndarray | None = None) -> np.ndarray:
    """A probability map [h, w] on a grid covering the input -> bool mask [H, W] of the image (> threshold).

    With a box (x0, y0, x1, y1) in image pixels, only the pixels whose centre lies inside it
    (x0 <= u + 1/2 < x1) are sampled and can be in the mask: the mask is cut to the box at full resolution,
    for the cost of the box alone."""
    H, W = resized.image_height, resized.image_width
    mask = np.zeros((H, W), bool)
    if box is None:
        c0, r0, c1, r1 = 0, 0, W, H
    else:
        c0, c1 = (int(np.clip(np.ceil(t - 0.5), 0, W)) for t in (box[0], box[2]))
        r0, r1 = (int(np.clip(np.ceil(t - 0.5), 0, H)) for t in (box[1], box[3]))
    if c1 <= c0 or r1 <= r0:
        return mask
    M = image_affine((prob.shape[1], prob.shape[0]), resized, input_size)
    M[:, 2] += M[:, 0] * c0 + M[:, 1] * r0  # the ROI's pixel (0, 0) is image pixel (c0, r0)
    roi = cv2.warpAffine(np.ascontiguousarray(prob, dtype=np.float32), M, (c1 - c0, r1 - r0),
                         flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    mask[r0:r1, c0:c1] = roi > threshold
    return mask


def _sorted(dets: list[Detection]) -> list[Detection]:
    return sorted(dets, key=lambda d: -d.score)


def _input_size(card: ModelCard) -> tuple[int, int]:
    return card.input.width, card.input.height


# ----------------------------------------------------------------------------------------------- class_logits


STRIP_ROWS = 32  # class_maps works in bands of image rows so that the C resampled planes stay in cache


def class_maps(logits: np.ndarray, resized: Resized,
               input_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Logits [C, h, w] -> (label [H, W], prob [H, W] float32) at the image size: the logits l are resampled
    bilinearly at the image pixels (`image_affine`), label = argmax_c l_c and prob = its softmax probability
    1 / sum_k exp(l_k - l_label).

    Band by band of STRIP_ROWS image rows, one channel plane at a time: the full-size [C, H, W] planes are
    never made (memory traffic, not arithmetic, is what this step costs)."""
    C, h, w = logits.shape
    M = image_affine((w, h), resized, input_size)
    H, W = resized.image_height, resized.image_width
    src = [np.ascontiguousarray(logits[c], dtype=np.float32) for c in range(C)]
    label = np.empty((H, W), np.uint8 if C <= 256 else np.int32)
    prob = np.empty((H, W), np.float32)
    planes = np.empty((C, STRIP_ROWS, W), np.float32)
    top_buf, tmp_buf = np.empty((STRIP_ROWS, W), np.float32), np.empty((STRIP_ROWS, W), np.float32)
    above_buf = np.empty((STRIP_ROWS, W), bool)
    for y0 in range(0, H, STRIP_ROWS):
        rows = min(STRIP_ROWS, H - y0)
        band = M.copy()
        band[:, 2] += M[:, 1] * y0  # the band's row v' is image row y0 + v'
        for c in range(C):
            cv2.warpAffine(src[c], band, (W, rows), dst=planes[c, :rows],
                           flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        top, tmp, above = top_buf[:rows], tmp_buf[:rows], above_buf[:rows]
        lab, total = label[y0:y0 + rows], prob[y0:y0 + rows]
        np.copyto(top, planes[0, :rows])
        lab.fill(0)
        for c in range(1, C):
            np.greater(planes[c, :rows], top, out=above)  # strict: ties go to the first class, as argmax
            lab[above] = c
            np.maximum(top, planes[c, :rows], out=top)
        total.fill(0.0)
        for c in range(C):
            np.subtract(planes[c, :rows], top, out=tmp)
            total += cv2.exp(tmp, dst=tmp)
        np.divide(1.0, total, out=total)
    return label, prob


def _detection(name, score, comp_roi, x, y, shape) -> Detection:
    """A detection from a component given in its bounding ROI (comp_roi bool [h, w] at column x, row y)."""
    mask = np.zeros(shape, bool)
    h, w = comp_roi.shape
    mask[y:y + h, x:x + w] = comp_roi
    return Detection(name, float(score), mask, np.array([x, y, x + w, y + h], dtype=np.float64))


def decode_class_logits(outputs: dict[str, np.ndarray], card: ModelCard, resized: Resized,
                        model: str = "<model>") -> list[Detection]:
    """Per-class logits [1, C, h, w] -> instances: bilinear logits at the image size, argmax, 8-connected
    components.

    Score of a component of class c = mean over its pixels of softmax_c = 1 / sum_k exp(l_k - l_c) (c is the
    argmax there). Components smaller than card.min_area or scoring under card.score_threshold are dropped.
    Components are found inside the connected blobs of non-background pixels (each class component lies in
    one): a blob of a single class is itself the component, others are split per class in their bounding box;
    a blob whose best probability is under the threshold holds no component to keep, which bounds the cost
    on noisy maps."""
    logits = np.asarray(outputs["logits"])
    if logits.ndim != 4 or logits.shape[0] != 1:
        raise QSRKError(f"{model}: class_logits: expected an output [1, C, h, w], got shape {logits.shape}")
    check_class_count(card, {"logits": logits.shape}, model)
    label, prob = class_maps(logits[0], resized, _input_size(card))
    shape, names = label.shape, card.classes
    bg = names.index(card.background) if card.background is not None else -1
    min_area = max(card.min_area, 1)
    dets = []
    if card.instances == "one_per_class":
        count = np.bincount(label.ravel(), minlength=len(names))
        mean = np.bincount(label.ravel(), weights=prob.ravel(), minlength=len(names)) / np.maximum(count, 1)
        for c in np.flatnonzero((count >= min_area) & (mean >= card.score_threshold)):
            if c != bg:
                mask = label == c
                rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
                dets.append(_detection(names[c], mean[c], mask[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1],
                                       cols[0], rows[0], shape))
        return _sorted(dets)
    foreground = (label != bg) if bg >= 0 else np.ones(shape, bool)
    n, blob, stats, _ = cv2.connectedComponentsWithStats(foreground.view(np.uint8), connectivity=8)
    area = stats[:, cv2.CC_STAT_AREA]
    cand = np.flatnonzero(area >= min_area)
    cand = cand[cand != 0] if bg >= 0 else cand  # blob label 0 is the background
    if len(cand) == 0:
        return []
    # per blob, vectorised: its best probability (no component inside it can score more) and its class range
    flat_blob, flat_label = blob.ravel(), label.ravel()
    best, hi = np.zeros(n, np.float32), np.zeros(n, label.dtype)
    lo = np.full(n, np.iinfo(label.dtype).max, label.dtype)
    np.maximum.at(best, flat_blob, prob.ravel())
    np.minimum.at(lo, flat_blob, flat_label)
    np.maximum.at(hi, flat_blob, flat_label)
    blob_mean = np.bincount(flat_blob, weights=prob.ravel(), minlength=n) / np.maximum(area, 1)
    for b in cand[best[cand] >= card.score_threshold]:
        x, y, w, h = stats[b, :4]
        in_blob = blob[y:y + h, x:x + w] == b
        if lo[b] == hi[b]:  # the blob is one component of one class
            if blob_mean[b] >= card.score_threshold:
                dets.append(_detection(names[lo[b]], blob_mean[b], in_blob, x, y, shape))
            continue
        lab, p = label[y:y + h, x:x + w], prob[y:y + h, x:x + w]
        for c in np.unique(lab[in_blob]):
            m, comp, st, _ = cv2.connectedComponentsWithStats((in_blob & (lab == c)).view(np.uint8),
                                                              connectivity=8)
            sub_area = st[:, cv2.CC_STAT_AREA]
            mean = np.bincount(comp.ravel(), weights=p.ravel(), minlength=m) / np.maximum(sub_area, 1)
            for k in range(1, m):
                if sub_area[k] >= min_area and mean[k] >= card.score_threshold:
                    cx, cy, cw, ch = st[k, :4]
                    dets.append(_detection(names[c], mean[k], comp[cy:cy + ch, cx:cx + cw] == k,
                                           x + cx, y + cy, shape))
    return _sorted(dets)


# --------------------------------------------------------------------------------------------------- yolo_seg


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU [N, M] of boxes a [N, 4] and b [M, 4] (x0, y0, x1, y1)."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod((rb - lt).clip(0), axis=2)
    area = lambda x: np.prod((x[:, 2:] - x[:, :2]).clip(0), axis=1)  # noqa: E731
    union = area(a)[:, None] + area(b)[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def nms(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou: float) -> np.ndarray:
    """Greedy per-class non-maximum suppression: indices kept, best score first.

    A box is suppressed when its IoU with a kept, better-scored box of the same class exceeds `iou`."""
    order = np.argsort(-scores, kind="stable")
    keep = []
    alive = np.ones(len(order), bool)
    b, c = boxes[order], classes[order]
    for i in range(len(order)):
        if not alive[i]:
            continue
        keep.append(order[i])
        rest = np.flatnonzero(alive[i + 1:]) + i + 1
        rest = rest[c[rest] == c[i]]
        alive[rest[box_iou(b[i:i + 1], b[rest])[0] > iou]] = False
    return np.asarray(keep, dtype=np.int64)


def decode_yolo_seg(outputs: dict[str, np.ndarray], card: ModelCard, resized: Resized,
                    model: str = "<model>", max_candidates: int = 3000) -> list[Detection]:
    """YOLO-seg: best class per candidate, score >= threshold, per-class NMS, masks from the prototypes.

    mask = sigmoid(coeffs @ protos) [Hp, Wp], sampled at the image pixels through the letterbox
    (`mask_to_image`), > card.mask_threshold, and cropped to the box there (pixel centres inside it):
    ultralytics' retina-mask path. Cropping the prototypes first (its low-resolution path) would round the
    box's corners off by up to one prototype pixel (stride 4 input pixels) after the bilinear upsampling."""
    out0, protos = np.asarray(outputs["output0"]), np.asarray(outputs["output1"])
    if out0.ndim != 3 or out0.shape[0] != 1 or protos.ndim != 4 or protos.shape[0] != 1:
        raise QSRKError(f"{model}: yolo_seg: expected output0 [1, 4 + nc + 32, N] and output1 "
                        f"[1, 32, Hp, Wp], got {out0.shape} and {protos.shape}")
    check_class_count(card, {"output0": out0.shape, "output1": protos.shape}, model)
    nc, nm = len(card.classes), protos.shape[1]
    pred = out0[0].T.astype(np.float32, copy=False)  # [N, 4 + nc + nm]
    cls_scores = pred[:, 4:4 + nc]
    cls = cls_scores.argmax(axis=1)
    score = cls_scores[np.arange(len(pred)), cls]
    cand = np.flatnonzero(score >= card.score_threshold)
    cand = cand[np.argsort(-score[cand], kind="stable")[:max_candidates]]
    cx, cy, w, h = pred[cand, :4].T
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1).astype(np.float64)
    kept = nms(boxes, score[cand], cls[cand], card.nms_iou)
    if card.background is not None:
        bg = card.classes.index(card.background)
        kept = kept[cls[cand[kept]] != bg]
    idx, boxes = cand[kept], boxes[kept]
    if len(idx) == 0:
        return []
    Hp, Wp = protos.shape[2:]
    lin = pred[idx, 4 + nc:4 + nc + nm] @ protos[0].reshape(nm, -1).astype(np.float32, copy=False)
    probs = (1.0 / (1.0 + np.exp(-lin))).reshape(-1, Hp, Wp)
    img_boxes = resized.to_image_boxes(boxes)
    return _sorted([Detection(card.classes[cls[i]], float(score[i]), mask_to_image(
        probs[k], resized, _input_size(card), card.mask_threshold, img_boxes[k]), img_boxes[k])
        for k, i in enumerate(idx)])


# --------------------------------------------------------------------------------------------------- maskrcnn


def decode_maskrcnn(outputs: dict[str, np.ndarray], card: ModelCard, resized: Resized,
                    model: str = "<model>") -> list[Detection]:
    """torchvision Mask R-CNN: score >= threshold, masks [N, 1, H_in, W_in] sampled at the image, > threshold.

    Labels index card.classes; one outside them means the card does not describe this model (QSRKError naming
    the card). Detections of the background class are dropped."""
    boxes = np.asarray(outputs["boxes"], dtype=np.float64).reshape(-1, 4)
    labels = np.asarray(outputs["labels"]).reshape(-1)
    scores = np.asarray(outputs["scores"], dtype=np.float64).reshape(-1)
    masks = np.asarray(outputs["masks"])
    n = len(scores)
    if len(boxes) != n or len(labels) != n or masks.ndim != 4 or masks.shape[:2] != (n, 1):
        raise QSRKError(f"{model}: maskrcnn: expected boxes [N, 4], labels [N], scores [N], "
                        f"masks [N, 1, H, W] with one N, got {boxes.shape}, {labels.shape}, {scores.shape}, "
                        f"{masks.shape}")
    bad = labels[(labels < 0) | (labels >= len(card.classes))]
    if bad.size:
        raise QSRKError(f"{card.source}: classes: the model {model} gives label {int(bad[0])}, outside "
                        f"the card's {len(card.classes)} classes {list(card.classes)} (labels index them "
                        f"from 0)")
    keep = np.flatnonzero(scores >= card.score_threshold)
    if card.background is not None:
        keep = keep[labels[keep] != card.classes.index(card.background)]
    size = (masks.shape[3], masks.shape[2])  # the masks are at the input size
    img_boxes = resized.to_image_boxes(boxes[keep])
    return _sorted([Detection(card.classes[labels[i]], float(scores[i]),
                              mask_to_image(masks[i, 0], resized, size, card.mask_threshold), img_boxes[k])
                    for k, i in enumerate(keep)])


DECODERS = {"class_logits": decode_class_logits, "yolo_seg": decode_yolo_seg, "maskrcnn": decode_maskrcnn}
