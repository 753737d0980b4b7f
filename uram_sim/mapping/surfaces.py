"""What one depth frame says about the world: hit points, and which of them lie on tops.

A pixel is on a *top surface* (a roof or the ground) when its world height equals that of
all four of its neighbours: on a horizontal surface neighbouring pixels hit at the
same height, on a wall they do not, and at a roof edge the neighbour falls to the ground.
Only tops tell the height of a column; a wall hit is only a lower bound. Both depth
backends give the same depth, so this works the same for both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uram_sim.sim.camera import DepthFrame


@dataclass(frozen=True)
class FrameSurfaces:
    """Per-pixel world geometry of a frame.

    Attributes:
        points_m: ``(H, W, 3)`` world hit points [m]; NaN where there was no return.
        hit: ``(H, W)`` True where the pixel returned a depth.
        top: ``(H, W)`` True where the hit lies on a horizontal top surface.
        camera_m: Camera position [m] (3,).
        rays_m: ``(H, W, 3)`` world direction of each pixel's ray, scaled to unit z-depth, so
            ``camera_m + depth · rays_m`` is the hit.
    """

    points_m: np.ndarray
    hit: np.ndarray
    top: np.ndarray
    camera_m: np.ndarray
    rays_m: np.ndarray


def frame_surfaces(frame: DepthFrame, flat_tolerance_m: float = 0.05) -> FrameSurfaces:
    """Back-project ``frame`` and classify its hits (see the module docstring).

    Args:
        frame: A depth frame.
        flat_tolerance_m: Largest height difference between neighbouring hits on a top [m].
    """
    rays = frame.ray_directions() @ frame.rotation.T
    depth = frame.depth_m.astype(np.float64)
    points = frame.position_m + rays * depth[..., None]
    hit = np.isfinite(depth)
    z = points[..., 2]
    h, w = z.shape
    # neighbours beyond the image border count as flat (edge padding), missing returns as not
    padded = np.pad(z, 1, mode="edge")
    top = hit.copy()
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        neighbour = padded[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
        top &= np.abs(neighbour - z) <= flat_tolerance_m  # NaN compares False
    return FrameSurfaces(points, hit, top, frame.position_m.copy(), rays)
