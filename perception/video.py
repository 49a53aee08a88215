"""A recorded RGB-D video on disk: the folder layout SimKitchen writes, which users can write for their own data.

<video>/rgb/000000.png ...       colour, 8-bit (read as RGB)
<video>/depth/000000.png ...     uint16 depth, value / depth_scale = metres along the optical axis, 0 = no reading
<video>/camera.json              intrinsics (fx, fy, cx, cy), depth_scale, camera_to_world, optional fps / times
<video>/masks/000000.png ...     optional: uint8/uint16 instance ids, 0 = background (masks computed elsewhere)
<video>/objects.json             optional: instance ids -> names ({"instances": [{"id": 1, "name": ...}]});
                                 a camera subfolder of a multi-camera video without its own reads the video's
<video>/tracks.parquet           optional: ground-truth tracks, whose label columns are carried over
Frame times: camera.json "times" (seconds, one per frame), else frame / "fps", else frame / 30.
"""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from qsr_kinematics.errors import QSRKError

from .camera import CameraModel, camera_from_dict

IMAGE_SUFFIXES = (".png", ".tif", ".tiff")


def read_image(path: Path, flags: int) -> np.ndarray:
    """cv2.imread that raises QSRKError naming the file when it is missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise QSRKError(f"{path}: image not found")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise QSRKError(f"{path}: cannot read the image (not a PNG/TIFF file, or corrupt)")
    return img


def _frames(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


class VideoFolder:
    """One RGB-D video folder (layout in the module docstring). Frames are matched by file name."""

    def __init__(self, path, shared=None):
        """shared: the multi-camera video folder this camera folder is in (perceive.camera_views), whose
        objects.json serves a camera folder that has none."""
        self.path = Path(path)
        self.shared = None if shared is None else Path(shared)
        if not self.path.is_dir():
            raise QSRKError(f"{self.path}: video folder not found")
        for sub in ("rgb", "depth"):
            if not (self.path / sub).is_dir():
                raise QSRKError(f"{self.path / sub}: folder not found (a video folder has rgb/ and depth/)")
        self.rgb_files = _frames(self.path / "rgb")
        if not self.rgb_files:
            raise QSRKError(f"{self.path / 'rgb'}: no PNG/TIFF frames")
        names = [p.name for p in self.rgb_files]
        self.depth_files = [self.path / "depth" / n for n in names]
        missing = [k for k, p in enumerate(self.depth_files) if not p.is_file()]
        if missing:
            raise QSRKError(f"{self.depth_files[missing[0]]}: depth frame missing for {self.rgb_files[missing[0]]}"
                            f" ({len(missing)} depth frames missing in all)")
        self.mask_files = ([self.path / "masks" / n for n in names] if (self.path / "masks").is_dir() else None)
        self.camera: CameraModel = camera_from_dict(self._json("camera.json", required=True),
                                                    source=str(self.path / "camera.json"))

    @property
    def name(self) -> str:
        return self.path.name

    def __len__(self) -> int:
        return len(self.rgb_files)

    def _json(self, name: str, required: bool = False, folder: Path | None = None):
        p = (self.path if folder is None else folder) / name
        if not p.is_file():
            if required:
                raise QSRKError(f"{p}: not found")
            return None
        try:
            return json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise QSRKError(f"{p}: cannot read JSON: {err}") from None

    @cached_property
    def times(self) -> np.ndarray:
        """Frame times in seconds [T]."""
        cam = self._json("camera.json") or {}
        if "times" in cam:
            t = np.asarray(cam["times"], dtype=np.float64)
            if t.shape != (len(self),) or not np.all(np.diff(t) > 0):
                raise QSRKError(f"{self.path / 'camera.json'}: times: expected {len(self)} increasing seconds, "
                                f"got {t.shape[0] if t.ndim else t} values")
            return t
        fps = float(cam.get("fps", 30.0))
        return np.arange(len(self)) / fps

    @cached_property
    def instance_names(self) -> dict[int, str]:
        """Instance id -> name from objects.json (empty when absent)."""
        folder = self.path
        if not (folder / "objects.json").is_file() and self.shared is not None:
            folder = self.shared
        where = folder / "objects.json"
        obj = self._json("objects.json", folder=folder) or {}
        instances = obj.get("instances", []) if isinstance(obj, dict) else None
        if not isinstance(instances, list):
            raise QSRKError(f"{where}: expected {{\"instances\": [{{\"id\": ID, \"name\": NAME}}, ...]}}, got "
                            f"{json.dumps(obj)[:80]}")
        names = {}
        for i, e in enumerate(instances):
            ident = e.get("id") if isinstance(e, dict) else None
            name = e.get("name") if isinstance(e, dict) else None
            if isinstance(ident, bool) or not isinstance(ident, int) or not isinstance(name, str) or not name:
                raise QSRKError(f"{where}: instances[{i}]: expected {{\"id\": an integer, \"name\": a non-empty "
                                f"string}}, got {json.dumps(e)[:80]}")
            names[ident] = name
        return names

    def rgb(self, k: int) -> np.ndarray:
        """Frame k's colour, uint8 [H, W, 3] RGB."""
        img = read_image(self.rgb_files[k], cv2.IMREAD_COLOR)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def depth_m(self, k: int) -> np.ndarray:
        """Frame k's depth in metres, float32 [H, W], 0 = no reading."""
        raw = read_image(self.depth_files[k], cv2.IMREAD_UNCHANGED)
        if raw.ndim != 2:
            raise QSRKError(f"{self.depth_files[k]}: depth: expected a single-channel image, got {raw.shape}")
        return raw.astype(np.float32) * np.float32(1.0 / self.camera.depth_scale)

    def masks(self, k: int) -> np.ndarray:
        """Frame k's instance-id image [H, W] (0 = background); needs a masks/ folder."""
        if self.mask_files is None:
            raise QSRKError(f"{self.path / 'masks'}: folder not found (needed for ground-truth masks)")
        m = read_image(self.mask_files[k], cv2.IMREAD_UNCHANGED)
        if m.ndim != 2:
            raise QSRKError(f"{self.mask_files[k]}: masks: expected a single-channel id image, got {m.shape}")
        return m

    def frame(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(rgb uint8 [H, W, 3], depth metres [H, W]); raises when their sizes differ, naming both files."""
        rgb, depth = self.rgb(k), self.depth_m(k)
        if rgb.shape[:2] != depth.shape:
            raise QSRKError(f"{self.depth_files[k]}: depth is {depth.shape[1]} x {depth.shape[0]} but "
                            f"{self.rgb_files[k]} is {rgb.shape[1]} x {rgb.shape[0]} (width x height)")
        return rgb, depth
