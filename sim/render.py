"""PNG pictures of pybullet scenes with the TinyRenderer (software rasteriser, works in DIRECT mode).

:func:`render` returns an ``(H, W, 3)`` uint8 array; :func:`save_png` writes it atomically;
:func:`render_task` builds a scene by name, renders it and writes the PNG.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from pgm.errors import DataError

from . import scenes as _scenes

# camera per scene: (eye, target) in metres
CAMERAS = {
    "tictactoe": ((1.55, -0.35, 1.05), (0.30, 0.0, 0.18)),
    "cleaning": ((1.60, -0.30, 1.15), (0.30, 0.0, 0.22)),
}

__all__ = ["render", "save_png", "render_task", "CAMERAS"]


MIN_SIZE, MAX_SIZE = 16, 4096
"""Image sides accepted by :func:`render` (pybullet's TinyRenderer crashes on very large ones)."""


def check_size(width, height) -> None:
    """Refuse (DataError) image sides that are not integers in ``MIN_SIZE..MAX_SIZE``."""
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not MIN_SIZE <= v <= MAX_SIZE:
            raise DataError(f"image {name} must be an integer from {MIN_SIZE} to {MAX_SIZE} pixels, got {v!r}")


@contextmanager
def _stdout_to_stderr():
    """Send what C/C++ code writes to file descriptor 1 to stderr, so stdout stays clean
    (``--json`` prints one JSON object there and nothing else)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def render(scene: _scenes.Scene, width: int = 640, height: int = 480, eye=None, target=None, fov: float = 50.0) -> np.ndarray:
    """Render ``scene`` from ``eye`` looking at ``target`` (defaults per scene, see :data:`CAMERAS`).

    Uses ``p.ER_TINY_RENDERER`` with a light from above, so it needs no display.  Returns an
    ``(height, width, 3)`` uint8 RGB array.  ``width`` and ``height`` must be integers from
    :data:`MIN_SIZE` to :data:`MAX_SIZE`; pybullet's messages go to stderr, never stdout.
    """
    from pgm.budget import check

    check_size(width, height)
    # pybullet returns the image as Python lists (about 4 list entries of 8+ bytes per pixel
    # for RGBA, depth and segmentation) before numpy sees it
    check(width * height * 9 * 40, f"rendering a {width}x{height} image", "choose a smaller --width/--height")
    p = _scenes._bullet()
    cam_eye, cam_target = CAMERAS.get(scene.name, CAMERAS["tictactoe"])
    eye = cam_eye if eye is None else eye
    target = cam_target if target is None else target
    view = p.computeViewMatrix(list(eye), list(target), [0, 0, 1], physicsClientId=scene.client)
    proj = p.computeProjectionMatrixFOV(fov, width / height, 0.05, 10.0, physicsClientId=scene.client)
    with _stdout_to_stderr():
        _, _, rgba, _, _ = p.getCameraImage(width, height, view, proj, renderer=p.ER_TINY_RENDERER,
                                            lightDirection=[0.4, 0.3, 1.0], shadow=1, physicsClientId=scene.client)
    rgba = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)
    return np.ascontiguousarray(rgba[..., :3])


def save_png(image: np.ndarray, path) -> Path:
    """Write an ``(H, W, 3)`` uint8 image to ``path`` as PNG through :func:`pgm.io.atomic_write_bytes`
    (encoded in memory first; only a regular file is replaced or created)."""
    import io

    from matplotlib.image import imsave

    from pgm.io import atomic_write_bytes, check_output_path

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise DataError(f"an image is (H, W, 3), got shape {image.shape}")
    check_output_path(path)
    buf = io.BytesIO()
    imsave(buf, image, format="png")
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def render_task(task: str, path, width: int = 640, height: int = 480, **scene_kwargs) -> dict:
    """Build the named scene (``tictactoe`` or ``cleaning``), render it, write a PNG.

    Returns ``{"path", "width", "height", "distinct_colours"}``.  The size and the output path
    are checked before the scene is built.
    """
    from pgm.io import check_output_path

    check_size(width, height)
    check_output_path(path)
    with _scenes.make_scene(task, **scene_kwargs) as scene:
        image = render(scene, width, height)
    save_png(image, path)
    colours = len(np.unique(image.reshape(-1, 3), axis=0))
    return {"path": str(path), "width": width, "height": height, "distinct_colours": int(colours)}
