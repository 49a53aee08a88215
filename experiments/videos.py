"""The protocol's SimKitchen video sets, rendered once and reused (paper section V; issue #10).

Set A (the shapes known beforehand) serves Tables II and IV, set B (new shapes) Table III. The default seed is 0:
the shipped segmenter trains on seeds 100 and 200 (docs/default_model.md), so these videos are held out from it.

Layout: <root>/<set folder>/ is one `generate_dataset` output (dataset.json, tracks.parquet, one folder per
video); the set folder's name carries every rendering parameter, so sets rendered at other sizes, rates or
durations sit side by side and are never mistaken for each other.
"""

from __future__ import annotations

from pathlib import Path


def set_folder_name(object_set: str, seed: int, duration: float, fps: float, width: int, height: int,
                    cameras: int = 1, depth_noise: float = 1.0) -> str:
    """e.g. 'A_s0_640x480_4hz_30s', 'A_s0_640x480_4hz_30s_2cam', 'A_s0_640x480_4hz_30s_noise2x': one folder per
    set and rendering parameters (the default camera count and noise leave the name as it was)."""
    name = f"{object_set}_s{seed}_{width}x{height}_{fps:g}hz_{duration:g}s"
    if cameras != 1:
        name += f"_{cameras}cam"
    if depth_noise != 1.0:
        name += f"_noise{depth_noise:g}x"
    return name


def ensure_videos(root, object_set: str, videos: int, seed: int = 0, duration: float = 30.0, fps: float = 4.0,
                  width: int = 640, height: int = 480, cameras: int = 1, depth_noise: float = 1.0,
                  progress: bool = True, workers: int | None = None) -> list[Path]:
    """The folders of videos 0..videos-1 of one SimKitchen set under root (see the module docstring), rendered
    by `experiments.simkitchen.generate_dataset` unless a finished rendering of at least that many videos with
    these parameters is there. Video i does not depend on how many are rendered (its own seed sequence), so a
    larger set extends a smaller one. workers: rendering processes (None = all cores)."""
    from experiments.simkitchen.dataset import (
        check_params,
        generate_dataset,
        render_params,
        rendered_videos,
        video_name,
    )

    check_params(videos, seed, object_set, fps, width, height, duration, cameras, depth_noise)
    folder = Path(root) / set_folder_name(object_set, seed, duration, fps, width, height, cameras, depth_noise)
    wanted = render_params(object_set, seed, fps, width, height, duration, cameras, depth_noise)
    if rendered_videos(folder, wanted) < videos:  # QSRKError for a folder of other parameters
        generate_dataset(folder, videos=videos, seed=seed, object_set=object_set, fps=fps, width=width,
                         height=height, duration=duration, cameras=cameras, depth_noise=depth_noise,
                         progress=progress, workers=workers)
    return [folder / video_name(object_set, seed, i) for i in range(videos)]
