"""PNG pictures of pybullet scenes with the TinyRenderer (software rasteriser, works in DIRECT mode).

:func:`render` returns an ``(H, W, 3)`` uint8 array; :func:`save_png` writes it atomically;
:func:`render_task` builds a scene by name, renders it and writes the PNG.
"""

from __future__ import annotations

import os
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


def render(scene: _scenes.Scene, width: int = 640, height: int = 480, eye=None, target=None, fov: float = 50.0) -> np.ndarray:
    """Render ``scene`` from ``eye`` looking at ``target`` (defaults per scene, see :data:`CAMERAS`).

    Uses ``p.ER_TINY_RENDERER`` with a light from above, so it needs no display.  Returns an
    ``(height, width, 3)`` uint8 RGB array.
    """
    p = _scenes._bullet()

    if width < 16 or height < 16:
        raise DataError(f"image size must be at least 16x16, got {width}x{height}")
    cam_eye, cam_target = CAMERAS.get(scene.name, CAMERAS["tictactoe"])
    eye = cam_eye if eye is None else eye
    target = cam_target if target is None else target
    view = p.computeViewMatrix(list(eye), list(target), [0, 0, 1], physicsClientId=scene.client)
    proj = p.computeProjectionMatrixFOV(fov, width / height, 0.05, 10.0, physicsClientId=scene.client)
    _, _, rgba, _, _ = p.getCameraImage(width, height, view, proj, renderer=p.ER_TINY_RENDERER,
                                        lightDirection=[0.4, 0.3, 1.0], shadow=1, physicsClientId=scene.client)
    rgba = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)
    return np.ascontiguousarray(rgba[..., :3])


def save_png(image: np.ndarray, path) -> Path:
    """Write an ``(H, W, 3)`` uint8 image to ``path`` as PNG (atomically: temp file + rename)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise DataError(f"an image is (H, W, 3), got shape {image.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    plt.imsave(tmp, image)
    os.replace(tmp, path)
    return path


def render_task(task: str, path, width: int = 640, height: int = 480, **scene_kwargs) -> dict:
    """Build the named scene (``tictactoe`` or ``cleaning``), render it, write a PNG.

    Returns ``{"path", "width", "height", "distinct_colours"}``.
    """
    with _scenes.make_scene(task, **scene_kwargs) as scene:
        image = render(scene, width, height)
    save_png(image, path)
    colours = len(np.unique(image.reshape(-1, 3), axis=0))
    return {"path": str(path), "width": width, "height": height, "distinct_colours": int(colours)}
