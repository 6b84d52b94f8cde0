"""The build's camera: orthographic, looking down world -Z (see :mod:`avatar.geometry.frames`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avatar.geometry.frames import project_orthographic


@dataclass(frozen=True)
class Camera:
    """Orthographic camera looking down world -Z: ``u = scale * x + cx``, ``v = -scale * y + cy``.

    Attributes:
        scale: pixels per metre.
        cx, cy: pixel position of the world origin.
        width, height: the photo's size in pixels.
    """

    scale: float
    cx: float
    cy: float
    width: int
    height: int

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world metres -> (N, 2) float64 pixels."""
        return project_orthographic(np.asarray(points, dtype=np.float64), self.scale, self.cx,
                                    self.cy)

    def translated(self, offset: np.ndarray) -> "Camera":
        """The camera that sees points moved by ``offset`` (3,) where it saw the originals."""
        return Camera(self.scale, self.cx - self.scale * float(offset[0]),
                      self.cy + self.scale * float(offset[1]), self.width, self.height)
