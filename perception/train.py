"""Train the default segmenter (perception/segnet.py) on SimKitchen video folders and ship it as ONNX + card.

python -m perception.train --train DIR [DIR ...] --val DIR [DIR ...] --out perception/models/simkitchen_seg.onnx
       [--epochs N] [--seed S] [--smoke] [--minutes M] [--resume]

DIR is a video folder (rgb/, depth/, masks/, camera.json: perception/video.py) or a folder of them (a SimKitchen
data set). Labels: mask value i = class i of CLASSES (SimKitchen instance ids). Every frame goes through
`model_card.preprocess` with the card being trained, the one preprocessing the runtime uses.

Loss per pixel at the logits' resolution: class-weighted cross-entropy, w_c ~ freq_c^(-1/2) (the hand, the apple
and the bottle cover well under 1 % of the pixels), plus a soft Dice term over the object classes of the batch.
Augmentation: random crops, per-sample colour gain / offset (an affine map of the normalised colour is an
affine map of the raw colour), small depth scale. AdamW with warm-up + cosine decay. A checkpoint (.npz:
parameters, optimiser state, epoch) is written after every epoch beside --out; --resume continues from it.
Validation IoU is measured as the runtime decodes: logits bilinearly resized to the original frame size
(640 x 480), argmax, against masks/*.png; the final figures come from the exported .onnx run by onnxruntime.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from qsr_kinematics.errors import QSRKError

from .decoders import class_maps
from .model_card import InputSpec, ModelCard, preprocess, save_card
from .segnet import (
    DEFAULT_WIDTHS,
    apply_segnet_nhwc,
    init_segnet,
    params_from_arrays,
    params_to_arrays,
    widths_of,
)
from .video import VideoFolder

CLASSES = ("background", "refrigerator", "dining_table", "bottle", "bowl", "apple", "cracker", "human", "hand",
           "body")
TARGET_CLASSES = ("refrigerator", "dining_table", "bottle", "bowl", "apple", "cracker", "human", "hand")
CHANNELS = ("r", "g", "b", "depth")


# ----------------------------------------------------------------------------------------------------- data

def video_folders(dirs) -> list[VideoFolder]:
    """Each DIR is a video folder (has rgb/) or a folder of video folders; sorted by name."""
    out = []
    for d in dirs:
        d = Path(d)
        if (d / "rgb").is_dir():
            out.append(VideoFolder(d))
        elif d.is_dir():
            subs = sorted(p for p in d.iterdir() if (p / "rgb").is_dir())
            if not subs:
                raise QSRKError(f"{d}: no video folders (folders with rgb/, depth/, masks/, camera.json) in it")
            out.extend(VideoFolder(p) for p in subs)
        else:
            raise QSRKError(f"{d}: folder not found")
    for v in out:
        if v.mask_files is None:
            raise QSRKError(f"{v.path / 'masks'}: folder not found (training needs ground-truth masks)")
    return out


def labels(video: VideoFolder, k: int, n_classes: int) -> np.ndarray:
    """Frame k's class image uint8 [H, W] (mask value = class index); values >= n_classes are an error."""
    m = video.masks(k)
    if m.max(initial=0) >= n_classes:
        raise QSRKError(f"{video.mask_files[k]}: mask value {int(m.max())} but the model has {n_classes} classes "
                        f"(0 .. {n_classes - 1})")
    return m.astype(np.uint8)


def channel_stats(videos: list[VideoFolder], every: int = 5) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Per-channel mean and std of r, g, b (value / 255) and depth (metres, 0 = no reading included) over every
    `every`-th frame: the card's normalisation."""
    s = np.zeros(4)
    s2 = np.zeros(4)
    n = 0
    for v in videos:
        for k in range(0, len(v), every):
            rgb, depth = v.frame(k)
            x = np.concatenate([rgb.reshape(-1, 3) / 255.0, depth.reshape(-1, 1).astype(np.float64)], axis=1)
            s += x.sum(0)
            s2 += (x * x).sum(0)
            n += x.shape[0]
    mean = s / n
    std = np.sqrt(np.maximum(s2 / n - mean ** 2, 1e-12))
    return tuple(round(float(m), 4) for m in mean), tuple(round(float(d), 4) for d in std)


def make_card(mean, std, width: int, height: int, name: str = "simkitchen-seg") -> ModelCard:
    return ModelCard(convention="class_logits",
                     input=InputSpec(width, height, CHANNELS, tuple(mean), tuple(std), "NCHW", "stretch", "image"),
                     classes=CLASSES, background="background", name=name, instances="components")


def load_frames(videos: list[VideoFolder], card: ModelCard, desc: str):
    """Network inputs x float32 [N, h_in, w_in, C] (NHWC, `preprocess`ed) and labels y uint8 [N, h_in, w_in]
    (masks resized to the input size, nearest)."""
    out_hw = (card.input.height, card.input.width)
    n = sum(len(v) for v in videos)
    x = np.empty((n, card.input.height, card.input.width, len(card.input.channels)), np.float32)
    y = np.empty((n, *out_hw), np.uint8)
    i = 0
    with tqdm(total=n, desc=desc, unit="frame") as bar:
        for v in videos:
            for k in range(len(v)):
                rgb, depth = v.frame(k)
                x[i] = preprocess(card, rgb, depth, source=str(v.rgb_files[k]))[0][0].transpose(1, 2, 0)
                y[i] = cv2.resize(labels(v, k, len(card.classes)), out_hw[::-1], interpolation=cv2.INTER_NEAREST)
                i += 1
                bar.update()
    return x, y


def class_weights(y: np.ndarray, n_classes: int, cap: float = 10.0) -> np.ndarray:
    """w_c = freq_c^(-1/2), scaled so the pixel-average weight is 1, capped at `cap` (absent classes get cap)."""
    freq = np.bincount(y.ravel(), minlength=n_classes).astype(np.float64) / y.size
    w = np.where(freq > 0, 1.0 / np.sqrt(np.maximum(freq, 1e-12)), 0.0)
    w = w / np.sum(freq * w)
    return np.minimum(np.where(freq > 0, w, cap), cap).astype(np.float32)


# ----------------------------------------------------------------------------------------------------- loss

def upsample2_linear(x: jax.Array, axis: int) -> jax.Array:
    """Bilinear 2x along `axis` with half-pixel centres and clamped edges (= cv2 INTER_LINEAR and
    jax.image.resize "linear" at scale 2): out[2i] = 3/4 x[i] + 1/4 x[i-1], out[2i+1] = 3/4 x[i] + 1/4 x[i+1].
    A fixed stencil, much cheaper to differentiate than the general resize."""
    n = x.shape[axis]
    first, last = jax.lax.slice_in_dim(x, 0, 1, axis=axis), jax.lax.slice_in_dim(x, n - 1, n, axis=axis)
    prev = jnp.concatenate([first, jax.lax.slice_in_dim(x, 0, n - 1, axis=axis)], axis)
    nxt = jnp.concatenate([jax.lax.slice_in_dim(x, 1, n, axis=axis), last], axis)
    y = jnp.stack([0.75 * x + 0.25 * prev, 0.75 * x + 0.25 * nxt], axis=axis + 1)
    return y.reshape(*x.shape[:axis], 2 * n, *x.shape[axis + 1:])


def loss_fn(params, x, y, weights, dice_weight: float = 0.5):
    """x [B, h_in, w_in, C], y int [B, h_in, w_in] -> weighted CE (sum_p w_y log p_y / sum_p w_y) + dice_weight *
    (1 - soft Dice averaged over the object classes present in the batch). Logits at a coarser resolution are
    first bilinearly resized to the labels' (half-pixel centres, as cv2 and the runtime's decode): the loss
    scores what the runtime's argmax will see, which matters for objects a few logit pixels wide."""
    logits = apply_segnet_nhwc(params, x)
    n = logits.shape[-1]
    if (2 * logits.shape[1], 2 * logits.shape[2]) == y.shape[1:3]:
        logits = upsample2_linear(upsample2_linear(logits, 1), 2)
    elif logits.shape[1:3] != y.shape[1:3]:
        logits = jax.image.resize(logits, (*y.shape, n), "linear")
    logp = jax.nn.log_softmax(logits, axis=-1)
    onehot = jax.nn.one_hot(y, n, dtype=logits.dtype)
    w = weights[y]
    ce = -jnp.sum(w * jnp.sum(onehot * logp, -1)) / jnp.sum(w)
    p = jnp.exp(logp)
    inter = jnp.sum(p * onehot, axis=(0, 1, 2))
    total = jnp.sum(p + onehot, axis=(0, 1, 2))
    present = (jnp.sum(onehot, axis=(0, 1, 2)) > 0).at[0].set(False)
    dice = (2 * inter + 1.0) / (total + 1.0)
    dice_loss = 1.0 - jnp.sum(jnp.where(present, dice, 0.0)) / jnp.maximum(jnp.sum(present), 1)
    return ce + dice_weight * dice_loss


def augment(key, x, rgb_std):
    """Per-sample colour gain (0.75-1.25, +-5 % per channel) and offset (+-0.06 of the raw range) on r, g, b, and
    a depth scale of 1 +- 3 %, applied in normalised units: raw' = g raw + o  <=>  x' = g x + (o + (g - 1) mean)
    / std; with the mean folded into the offset draw, x' = g x + o'."""
    b = x.shape[0]
    k1, k2, k3, k4 = jax.random.split(key, 4)
    gain = jax.random.uniform(k1, (b, 1, 1, 1), minval=0.75, maxval=1.25)
    gain = gain * jax.random.uniform(k2, (b, 1, 1, 3), minval=0.95, maxval=1.05)
    offset = jax.random.uniform(k3, (b, 1, 1, 3), minval=-0.06, maxval=0.06) / rgb_std
    dscale = jax.random.uniform(k4, (b, 1, 1, 1), minval=0.97, maxval=1.03)
    rgb = x[..., :3] * gain + offset
    return jnp.concatenate([rgb, x[..., 3:] * dscale], axis=-1)


def make_train_step(optimiser, weights, rgb_std):
    weights = jnp.asarray(weights)
    rgb_std = jnp.asarray(rgb_std, jnp.float32)

    @jax.jit
    def step(params, opt_state, key, x, y):
        x = augment(key, x, rgb_std)
        loss, grads = jax.value_and_grad(loss_fn)(params, x, y.astype(jnp.int32), weights)
        updates, opt_state = optimiser.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    return step


def crops(rng: np.random.Generator, x, y, idx, crop_hw, stride: int):
    """Random crops crop_hw of the inputs x [N, H, W, C] and labels y [N, H, W] (a multiple of `stride`, at an
    offset that is a multiple of it, so the logit grid stays aligned)."""
    ch, cw = crop_hw
    H, W = x.shape[1:3]
    xs = np.empty((len(idx), ch, cw, x.shape[3]), np.float32)
    ys = np.empty((len(idx), ch, cw), np.uint8)
    for j, i in enumerate(idx):
        r0 = stride * rng.integers(0, (H - ch) // stride + 1)
        c0 = stride * rng.integers(0, (W - cw) // stride + 1)
        xs[j] = x[i, r0:r0 + ch, c0:c0 + cw]
        ys[j] = y[i, r0:r0 + ch, c0:c0 + cw]
    return xs, ys


# ----------------------------------------------------------------------------------------------- validation

def confusion_iou(inter: np.ndarray, union: np.ndarray, classes) -> dict[str, float]:
    """IoU_c = |pred = c and true = c| / |pred = c or true = c| summed over all frames (NaN when both empty)."""
    return {c: (float(inter[i] / union[i]) if union[i] > 0 else float("nan")) for i, c in enumerate(classes)}


def evaluate(predict, videos: list[VideoFolder], card: ModelCard, every: int = 1, desc: str = "val"):
    """Per-class IoU at the frames' own size after the runtime's class_logits decode (decoders.class_maps:
    logits resampled bilinearly to the frame, argmax); predict(x [1, C, h, w]) -> logits [C, h', w'] (numpy)."""
    n = len(card.classes)
    inter, union = np.zeros(n), np.zeros(n)
    frames = [(v, k) for v in videos for k in range(0, len(v), every)]
    for v, k in tqdm(frames, desc=desc, unit="frame", leave=False):
        rgb, depth = v.frame(k)
        x, resized = preprocess(card, rgb, depth, source=str(v.rgb_files[k]))
        pred, _ = class_maps(predict(x), resized, (card.input.width, card.input.height))  # the runtime's decode
        true = labels(v, k, n)
        for c in range(n):
            p, t = pred == c, true == c
            inter[c] += np.count_nonzero(p & t)
            union[c] += np.count_nonzero(p | t)
    iou = confusion_iou(inter, union, card.classes)
    mean = float(np.nanmean([iou[c] for c in TARGET_CLASSES]))
    return iou, mean


def jax_predictor(params):
    f = jax.jit(lambda p, x: apply_segnet_nhwc(p, x))

    def predict(x_nchw):
        return np.asarray(f(params, jnp.asarray(x_nchw.transpose(0, 2, 3, 1))))[0].transpose(2, 0, 1)

    return predict


def onnx_predictor(path):
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    return lambda x: sess.run(None, {name: x})[0][0]


def time_onnx(path, card: ModelCard, runs: int = 30) -> float:
    """Median milliseconds of one onnxruntime CPU run (batch 1) after 5 warm-up runs."""
    predict = onnx_predictor(path)
    x = np.random.default_rng(0).standard_normal(
        (1, len(card.input.channels), card.input.height, card.input.width)).astype(np.float32)
    for _ in range(5):
        predict(x)
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        predict(x)
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


# ----------------------------------------------------------------------------------------------- checkpoints

def save_checkpoint(path: Path, params, opt_state, epoch: int, meta: dict) -> None:
    arrays = {f"p_{k}": v for k, v in params_to_arrays(params).items()}
    for i, leaf in enumerate(jax.tree_util.tree_leaves(opt_state)):
        arrays[f"opt_{i}"] = np.asarray(leaf)
    from qsr_kinematics.outputs import atomic_output

    with atomic_output(path) as tmp:  # an interruption never leaves half a checkpoint
        np.savez(tmp, epoch=np.asarray(epoch), meta=np.asarray(json.dumps(meta)), **arrays)


def load_checkpoint(path: Path, opt_state_like):
    try:
        z = np.load(path)
        params = params_from_arrays({k[2:]: z[k] for k in z.files if k.startswith("p_")}, source=str(path))
        leaves, tree = jax.tree_util.tree_flatten(opt_state_like)
        opt_state = jax.tree_util.tree_unflatten(tree, [jnp.asarray(z[f"opt_{i}"]) for i in range(len(leaves))])
        return params, opt_state, int(z["epoch"]), json.loads(str(z["meta"]))
    except (OSError, KeyError, ValueError) as err:
        raise QSRKError(f"{path}: cannot resume from the checkpoint: {err}") from None


# ------------------------------------------------------------------------------------------------------ main

def train(args) -> dict:
    t_start = time.perf_counter()
    out = Path(args.out)
    ckpt = out.with_suffix(".ckpt.npz")
    out.parent.mkdir(parents=True, exist_ok=True)
    train_videos, val_videos = video_folders(args.train), video_folders(args.val)
    mean, std = channel_stats(train_videos, every=args.stats_every)
    card = make_card(mean, std, args.width, args.height)
    s = args.stem_stride
    x, y = load_frames(train_videos, card, "load train")
    weights = class_weights(y, len(CLASSES))
    print("mean", mean, "std", std, "class weights", dict(zip(CLASSES, np.round(weights, 2).tolist(), strict=True)), flush=True)

    crop_hw = (min(args.crop[0], card.input.height), min(args.crop[1], card.input.width))
    crop_hw = (crop_hw[0] - crop_hw[0] % s, crop_hw[1] - crop_hw[1] % s)
    steps_per_epoch = max(1, len(x) // args.batch)
    if args.max_steps:
        steps_per_epoch = min(steps_per_epoch, args.max_steps)
    total = steps_per_epoch * args.epochs
    schedule = optax.warmup_cosine_decay_schedule(0.0, args.lr, min(200, max(1, total // 10)), total, args.lr * 0.02)
    optimiser = optax.adamw(schedule, weight_decay=args.weight_decay)
    key = jax.random.PRNGKey(args.seed)
    params = init_segnet(key, len(CHANNELS), len(CLASSES), args.widths, s)
    opt_state = optimiser.init(params)
    epoch0 = 0
    if args.resume and ckpt.is_file():
        params, opt_state, epoch0, _ = load_checkpoint(ckpt, opt_state)
        print(f"resumed from {ckpt} after epoch {epoch0}", flush=True)
    step = make_train_step(optimiser, weights, std[:3])
    rng = np.random.default_rng(args.seed)
    history, deadline = [], t_start + 60.0 * args.minutes if args.minutes else None
    epoch = epoch0
    for epoch in range(epoch0 + 1, args.epochs + 1):
        rng = np.random.default_rng([args.seed, epoch])
        order = rng.permutation(len(x))
        losses = []
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch}/{args.epochs}", unit="step")
        for b in bar:
            xb, yb = crops(rng, x, y, order[b * args.batch:(b + 1) * args.batch], crop_hw, s)
            params, opt_state, loss = step(params, opt_state, jax.random.fold_in(key, epoch * 100003 + b), xb, yb)
            if b % 10 == 0:
                losses.append(float(loss))
                bar.set_postfix(loss=f"{losses[-1]:.3f}")
        bar.close()
        record = {"epoch": epoch, "loss": float(np.mean(losses)), "seconds": round(time.perf_counter() - t_start)}
        if args.val_every and (epoch % args.val_every == 0 or epoch == args.epochs):
            _, record["val_mean_iou"] = evaluate(jax_predictor(params), val_videos, card, every=args.val_stride)
        history.append(record)
        print(json.dumps(record), flush=True)
        save_checkpoint(ckpt, params, opt_state, epoch, {"card": card.to_dict(), "history": history})
        if deadline and time.perf_counter() > deadline:
            print(f"time budget of {args.minutes} min reached after epoch {epoch}", flush=True)
            break
    train_seconds = time.perf_counter() - t_start

    from .onnx_export import export_segnet  # the optional train extra: onnx

    export_segnet(params, card, out)
    iou, mean_iou = evaluate(onnx_predictor(out), val_videos, card, desc="val (onnx)")
    ms = time_onnx(out, card)
    extra = {
        "training": {"train": [str(p) for p in args.train], "val": [str(p) for p in args.val],
                     "train_frames": int(len(x)), "val_frames": int(sum(len(v) for v in val_videos)),
                     "epochs": int(epoch), "epochs_planned": int(args.epochs), "steps_per_epoch": steps_per_epoch,
                     "batch": args.batch, "crop": list(crop_hw), "lr": args.lr, "seed": args.seed,
                     "widths": list(widths_of(params)), "stem_stride": s,
                     "class_weights": dict(zip(CLASSES, [round(float(w), 3) for w in weights], strict=True)),
                     "seconds": round(train_seconds, 1), "history": history},
        "metrics": {"val_iou": {c: (round(v, 4) if np.isfinite(v) else None) for c, v in iou.items()},
                    "val_mean_iou": round(mean_iou, 4),
                    "mean_over": list(TARGET_CLASSES), "decode": "bilinear logits to the frame size, argmax",
                    "onnx_cpu_ms_median": round(ms, 2)},
    }
    save_card(card, out.with_suffix(".json"), extra=extra)
    print(json.dumps({"val_mean_iou": round(mean_iou, 4), "val_iou": extra["metrics"]["val_iou"],
                      "onnx_cpu_ms_median": round(ms, 2), "seconds": round(train_seconds, 1)}), flush=True)
    return extra


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m perception.train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", nargs="+", required=True, help="video folders or folders of them")
    ap.add_argument("--val", nargs="+", required=True, help="held-out video folders or folders of them")
    ap.add_argument("--out", required=True, help="the .onnx to write (its card: same name, .json)")
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--smoke", action="store_true", help="a tiny network, 2 epochs of 2 steps: checks the pipeline")
    ap.add_argument("--minutes", type=float, default=None, help="stop after the epoch that passes this budget")
    ap.add_argument("--resume", action="store_true", help="continue from the checkpoint beside --out")
    ap.add_argument("--widths", type=int, nargs="+", default=list(DEFAULT_WIDTHS))
    ap.add_argument("--stem-stride", type=int, default=2, choices=(1, 2))
    ap.add_argument("--width", type=int, default=320, help="network input width")
    ap.add_argument("--height", type=int, default=240, help="network input height")
    ap.add_argument("--crop", type=int, nargs=2, default=(192, 256), metavar=("H", "W"))
    ap.add_argument("--batch", type=int, default=6)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--max-steps", type=int, default=None, help="cap on steps per epoch")
    ap.add_argument("--val-every", type=int, default=3, help="validate every N epochs (0 = only at the end)")
    ap.add_argument("--val-stride", type=int, default=3, help="validate on every k-th frame during training")
    ap.add_argument("--stats-every", type=int, default=5, help="mean/std from every k-th training frame")
    args = ap.parse_args(argv)
    if args.smoke:
        args.widths, args.epochs, args.max_steps, args.batch = [4, 8], 2, 2, 2
        args.width, args.height, args.crop, args.val_every, args.stats_every = 80, 64, (32, 48), 0, 1
    if args.epochs < 1 or args.batch < 1:
        ap.error("--epochs and --batch must be >= 1")
    return args


def main(argv=None) -> int:
    try:
        train(parse_args(argv))
    except QSRKError as err:
        print(f"error: {err}")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
