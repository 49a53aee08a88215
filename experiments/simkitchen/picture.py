"""One rendered frame as a picture: RGB | depth (colour-mapped, black = no reading) | instance mask.

`python -m experiments.simkitchen.picture --out docs/img/simkitchen_frame.png [--seed 0 --video 0 --frame K]`;
without --frame it picks the frame with the door open and the most tracked objects in sight.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from . import scene as S
from .dataset import simulate_video, video_rngs
from .frames import Frame, VideoRenderer

PALETTE = {0: (40, 40, 40), 1: (230, 230, 230), 2: (40, 110, 200), 3: (255, 80, 80), 4: (255, 210, 0),
           5: (0, 200, 0), 6: (255, 130, 0), 7: (180, 60, 255), 8: (255, 0, 200), 9: (120, 90, 160)}


def depth_colour(depth: np.ndarray, scale: float = 1000.0, near: float = 0.5, far: float = 4.5) -> np.ndarray:
    """RGB [H, W, 3] of a uint16 depth [H, W]: turbo over [near, far] metres, black where there is no reading."""
    z = depth.astype(np.float32) / scale
    g = np.clip((z - near) / (far - near) * 255, 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(g, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[depth == 0] = 0
    return rgb


def mask_colour(mask: np.ndarray) -> np.ndarray:
    """RGB [H, W, 3] of an instance mask [H, W] with a fixed colour per id."""
    lut = np.zeros((256, 3), np.uint8)
    for k, c in PALETTE.items():
        lut[k] = c
    return lut[mask]


def side_by_side(fr: Frame, scale: float = 1000.0) -> np.ndarray:
    """RGB [H, 3 W, 3]: the frame's colour, depth and mask images with titles."""
    panels = [fr.rgb.copy(), depth_colour(fr.depth, scale), mask_colour(fr.mask)]
    h = fr.rgb.shape[0]
    for img, title in zip(panels, ("RGB", "depth (0.5-4.5 m, black = none)", "instance mask"), strict=True):
        cv2.putText(img, title, (8, max(14, h // 22)), cv2.FONT_HERSHEY_SIMPLEX, h / 900, (255, 255, 255), 2,
                    cv2.LINE_AA)
    legend = panels[2]
    y = max(30, h // 10)
    for name, iid in S.INSTANCES.items():
        if iid in np.unique(fr.mask):
            cv2.putText(legend, name, (8, y), cv2.FONT_HERSHEY_SIMPLEX, h / 1100, PALETTE[iid], 1, cv2.LINE_AA)
            y += max(12, h // 26)
    return np.concatenate(panels, axis=1)


def pick_frame(states: dict, masks) -> int:
    """Index of the frame with the door open and the most tracked instances visible (ties: the earliest)."""
    score = [len(set(np.unique(m)) & set(range(1, 9))) + (10 if states["door"][k] > 0.5 else 0)
             for k, m in enumerate(masks)]
    return int(np.argmax(score))


def save_picture(out, seed: int = 0, video: int = 0, frame: int | None = None, object_set: str = "A",
                 width: int = 640, height: int = 480) -> dict:
    """Render one frame of video `video` of the data set with `seed` and write the picture; returns its facts."""
    script, t, states = simulate_video(seed, video, object_set, 4.0, 30.0)
    renderer = VideoRenderer(width, height, video_rngs(seed, video)[1])
    if frame is None:  # cheap preview pass at low resolution to choose the frame
        small = VideoRenderer(80, 60, np.random.default_rng(0))
        frame = pick_frame(states, [small.render_state(states, k, script.parts).mask for k in range(len(t))])
    frames = [renderer.render_state(states, k, script.parts) for k in range(frame + 1)]  # same noise as on disk
    img = side_by_side(frames[-1], renderer.cam.depth_scale)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return {"out": str(out), "seed": seed, "video": video, "frame": frame, "t": float(t[frame])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.simkitchen.picture", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/img/simkitchen_frame.png")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--video", type=int, default=0)
    ap.add_argument("--frame", type=int, default=None)
    ap.add_argument("--object-set", default="A")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    a = ap.parse_args(argv)
    print(save_picture(a.out, a.seed, a.video, a.frame, a.object_set, a.width, a.height))
    return 0


if __name__ == "__main__":
    sys.exit(main())
