"""Ground truth of a simulated needle as an image (in plane, with pixel noise) or a CT (3D) would give it."""

from __future__ import annotations

import numpy as np

from .kirchhoff_rod import RodSimulation
from .path_following import PathSimulation


def image_truth(sim: RodSimulation | PathSimulation, rng: np.random.Generator | None = None, *, spacing_mm: float = 1.0,
                noise_mm: float = 0.05) -> np.ndarray:
    """In-plane ground truth as image analysis gives it: (z, y) at uniform z, with pixel noise.

    A needle that turns back in z is sampled at uniform arclength instead.

    The paper's camera resolves 10 mm in 55 px (0.18 mm/px); a skeleton's centre line is good to a
    fraction of a pixel, hence 0.05 mm.

    Returns
    -------
    ndarray, shape (M, 2)
        Columns z_mm, y_mm, from z = 0 to the tip's z.
    """
    z, y = sim.positions_mm[:, 2], sim.positions_mm[:, 1]
    if np.all(np.diff(z) > 0):
        zs = np.arange(0.0, z[-1], spacing_mm)
        zs = np.append(zs, z[-1]) if z[-1] - zs[-1] > 1e-9 else zs
        pts = np.column_stack([zs, np.interp(zs, z, y)])
    else:
        # a needle that turns back in z: the image still shows a curve; sample it along its length
        s = np.arange(0.0, sim.depth_mm, spacing_mm)
        s = np.append(s, sim.depth_mm) if sim.depth_mm - s[-1] > 1e-9 else s
        pts = np.column_stack([np.interp(s, sim.s_mm, z), np.interp(s, sim.s_mm, y)])
    if rng is not None and noise_mm > 0:
        pts[:, 1] += rng.normal(0.0, noise_mm, size=len(pts))
    return pts


def truth_3d(sim: RodSimulation | PathSimulation, *, spacing_mm: float = 1.0) -> np.ndarray:
    """Exact 3D ground truth (as from CT): (x, y, z) at uniform arclength; shape (M, 3)."""
    s = np.arange(0.0, sim.depth_mm, spacing_mm)
    s = np.append(s, sim.depth_mm) if sim.depth_mm - s[-1] > 1e-9 else s
    return np.column_stack([np.interp(s, sim.s_mm, sim.positions_mm[:, i]) for i in range(3)])
