"""A small raster canvas in world coordinates for the envs' ``render_mode="rgb_array"`` (numpy only).

Each primitive is a mask over the pixel grid, so a frame of a few shapes costs well under a millisecond and
needs no display, no pygame and no matplotlib backend.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["Canvas"]

Color = tuple[int, int, int]


class Canvas:
    """``width_px`` x ``height_px`` RGB image showing the world box ``[x0, x1] x [y0, y1]`` (metres, y up)."""

    def __init__(
        self,
        width_px: int,
        height_px: int,
        x0: float,
        x1: float,
        y0: float,
        y1: float,
        background: Color = (255, 255, 255),
    ) -> None:
        self.img = np.empty((height_px, width_px, 3), dtype=np.uint8)
        self.img[:] = background
        self.px_m = (x1 - x0) / width_px  # metres per pixel
        xs = x0 + (np.arange(width_px) + 0.5) * (x1 - x0) / width_px
        ys = y1 - (np.arange(height_px) + 0.5) * (y1 - y0) / height_px  # row 0 is the top
        self.X, self.Y = np.meshgrid(xs, ys)

    def _paint(self, mask: np.ndarray, color: Color) -> None:
        self.img[mask] = color

    def rect(self, x0: float, y0: float, x1: float, y1: float, color: Color) -> None:
        """Filled axis-aligned rectangle."""
        lo_x, hi_x = min(x0, x1), max(x0, x1)
        lo_y, hi_y = min(y0, y1), max(y0, y1)
        self._paint((self.X >= lo_x) & (self.X <= hi_x) & (self.Y >= lo_y) & (self.Y <= hi_y), color)

    def circle(self, cx: float, cy: float, r: float, color: Color) -> None:
        """Filled disc (at least one pixel wide)."""
        r = max(r, self.px_m)
        self._paint((self.X - cx) ** 2 + (self.Y - cy) ** 2 <= r * r, color)

    def line(self, p0: Sequence[float], p1: Sequence[float], width_m: float, color: Color) -> None:
        """Segment ``p0``-``p1`` of thickness ``width_m`` (at least one pixel)."""
        ax, ay = float(p0[0]), float(p0[1])
        dx, dy = float(p1[0]) - ax, float(p1[1]) - ay
        n2 = dx * dx + dy * dy
        t = np.zeros_like(self.X) if n2 == 0.0 else np.clip(((self.X - ax) * dx + (self.Y - ay) * dy) / n2, 0.0, 1.0)
        half = max(width_m, self.px_m) / 2
        self._paint((self.X - (ax + t * dx)) ** 2 + (self.Y - (ay + t * dy)) ** 2 <= half * half, color)

    def image(self) -> np.ndarray:
        """The frame, ``uint8`` of shape (height, width, 3)."""
        return self.img.copy()
