"""Rendering one video's frames: the static layer once, then per frame the moving primitives and the sensor.

Outputs per frame: RGB [H, W, 3] uint8, depth [H, W] uint16 (mm, 0 = no reading), instance mask [H, W] uint8,
and the exact (noise-free) depth [H, W] float32 for tests.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np

from . import scene as S
from .prims import dynamic_prims, static_prims
from .render import (
    Layer,
    camera_rays,
    cast,
    depth_sigma,
    sensor_depth,
    shade,
    video_lighting,
    video_materials,
)


class Frame(NamedTuple):
    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    exact_depth: np.ndarray


@lru_cache(maxsize=4)
def _static(width: int, height: int, camera: int) -> tuple[S.Camera, np.ndarray, Layer, list, list]:
    """Camera, rays [H, W, 3] and the z-buffer of the static primitives (shared by all videos of a size)."""
    cam = S.camera(width, height, camera)
    rays = camera_rays(cam)
    prims = static_prims()
    layer, rects = cast(prims, cam, rays)
    return cam, rays, layer, prims, rects


class VideoRenderer:
    """Renders frames of one video with its own colours, light and sensor noise (all from rng).

    camera: an index of scene.CAMERA_POSES; look: (materials, light) of the video's first camera, so that a
    second camera sees the same scene (rng then only draws its sensor noise); depth_noise: a factor on the
    depth sensor's noise sigma (render.depth_sigma), 1 = the default sensor."""

    def __init__(self, width: int, height: int, rng: np.random.Generator, camera: int = 0, look=None,
                 depth_noise: float = 1.0):
        self.cam, self.rays, self.static, sprims, srects = _static(width, height, camera)
        self.rng = rng
        self.depth_noise = depth_noise
        self.materials, self.light = look if look is not None else (video_materials(rng), video_lighting(rng))
        H, W = height, width
        self.rgb0 = np.zeros((H, W, 3), np.float32)
        self.inst0 = np.zeros((H, W), np.uint8)
        self.cosv0 = np.ones((H, W), np.float32)
        shade(self.static, sprims, srects, self.materials, self.light, self.cam, self.rays, self.rgb0, self.inst0,
              self.cosv0)
        self.normals = np.zeros((H, W, 3), np.float32)
        # sensor noise of the colour camera: one tile per video, cut at a random offset per frame
        self.noise = rng.normal(0.0, 2.2, (H + 16, W + 16, 3)).astype(np.float32)

    def render(self, prims) -> Frame:
        layer, rects = cast(prims, self.cam, self.rays, self.static.t, self.normals)
        rgb, inst, cosv = self.rgb0.copy(), self.inst0.copy(), self.cosv0.copy()
        shade(layer, prims, rects, self.materials, self.light, self.cam, self.rays, rgb, inst, cosv)
        H, W = inst.shape
        dv, du = (int(v) for v in self.rng.integers(0, 16, 2))
        gain = np.float32(self.rng.uniform(0.985, 1.015))
        img = rgb * (255.0 * gain) + self.noise[dv:dv + H, du:du + W]
        img = np.clip(img, 0, 255).astype(np.uint8)
        depth = sensor_depth(layer.t, cosv, self.rng, self.cam.depth_scale, self.depth_noise)
        return Frame(img, depth, inst, layer.t)

    def render_state(self, states: dict, k: int, parts: dict) -> Frame:
        return self.render(dynamic_prims(states, k, parts))


__all__ = ["Frame", "VideoRenderer", "depth_sigma"]
