"""The needle's sub-pixel centerline in one image (:func:`extract_needle`).

:mod:`.segment` finds the needle's region and ordered skeleton path; this module trims the
path's forked ends, smooths it, moves each point to the centroid of the needle's response across
it and extends both ends to where the response falls to half contrast.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.interpolate import make_smoothing_spline

from .image import _check_origin, _grey
from .segment import Segmentation, segment_needle


@dataclass(frozen=True)
class NeedleExtraction:
    """The needle found in one image.

    Attributes
    ----------
    centerline_px : ndarray (n, 2)
        Sub-pixel centerline ``(u, v)``, about 1 px apart, ordered from the insertion side to
        the tip; both ends sit where the needle's contrast falls to half.
    skeleton_path_px : ndarray (m, 2)
        The skeleton pixels of the path it was refined from, same order.
    response : ndarray (H, W) float32
        Dark-structure response (black top-hat of the image), grey levels.
    mask : ndarray (H, W) bool
        The cleaned needle region (all parts joined into the path).
    skeleton : ndarray (H, W) bool
        Morphological skeleton of ``mask``.
    threshold : float
        Threshold applied to ``response``, grey levels.
    width_px : float
        Needle width estimated from the mask, pixels.
    contrast : float
        Median response along the centerline, grey levels.
    tip_at_border : bool
        The needle leaves the image at its tip end: the tip found is the image border, not the
        needle's tip.
    """

    centerline_px: np.ndarray
    skeleton_path_px: np.ndarray
    response: np.ndarray
    mask: np.ndarray
    skeleton: np.ndarray
    threshold: float
    width_px: float
    contrast: float
    tip_at_border: bool = False

    @property
    def tip_px(self) -> np.ndarray:
        """The tip ``(u, v)`` in pixels."""
        return self.centerline_px[-1]


def extract_needle(
    image: np.ndarray,
    *,
    origin_px: Sequence[float] | None = None,
    axis_deg: float | None = None,
    threshold: float | None = None,
    background_radius_px: int = 12,
    opening_radius_px: int = 1,
    min_area_px: int = 40,
    max_gap_px: float = 20.0,
    min_length_px: float = 20.0,
    min_path_fraction: float = 0.6,
    bright: bool = False,
    source: str = "image",
) -> NeedleExtraction:
    """Find the needle (a dark, thin, elongated region) and its sub-pixel centerline.

    Parameters
    ----------
    image : ndarray (H, W) or (H, W, 3)
        Grey or BGR image, preferably undistorted (:func:`undistort_image`); the needle is darker
        than its surroundings.
    origin_px : (u, v), optional
        Insertion point, pixels; must lie inside the image.
    axis_deg : float, optional
        Insertion direction in the image, degrees counter-clockwise from the +u axis as seen on
        screen (0 = to the right, 90 = up). With it the path is ordered so that its projection on
        the axis grows; otherwise from the end nearer ``origin_px``.
    threshold : float, optional
        Threshold on the dark-structure response (grey levels above the local background).
        Default: Otsu's threshold of the response, and if that does not give one needle (a dark,
        wide grid caught with it), the upper threshold of a three-class Otsu.
    background_radius_px : int
        Radius of the black top-hat; dark structures narrower than twice it are kept, slower
        shading is removed.
    opening_radius_px : int
        Radius of the morphological opening of the thresholded mask; removes lines (grid, scratches)
        and specks up to about twice it wide. Must stay below half the needle width.
    min_area_px : int
        Regions smaller than this after the opening are noise and dropped.
    max_gap_px : float
        Pieces whose skeleton ends are at most this far apart are one needle seen with a gap
        (occlusion, glare); farther pieces are separate objects and refused.
    min_length_px : float
        Shortest needle accepted.
    min_path_fraction : float
        Least share of the skeleton's pixels on its longest path; below it the region is a
        network or blob (e.g. the grid caught by too low a threshold), not a needle.
    bright : bool
        The needle is brighter than its surroundings (e.g. a lit, polished shaft on a dark
        phantom): the response is then the white top-hat.
    source : str
        Name of the image for messages.

    Returns
    -------
    NeedleExtraction

    Raises
    ------
    InputFileError
        If there is no needle, more than one separate dark region, or the origin is outside.
    """
    grey = _grey(image, source)
    if origin_px is not None:
        _check_origin(origin_px, grey.shape, source)
    seg = segment_needle(
        grey,
        threshold=threshold,
        background_radius_px=background_radius_px,
        opening_radius_px=opening_radius_px,
        min_area_px=min_area_px,
        max_gap_px=max_gap_px,
        min_length_px=min_length_px,
        min_path_fraction=min_path_fraction,
        origin_px=origin_px,
        axis_deg=axis_deg,
        bright=bright,
        source=source,
    )
    return _centerline(seg, grey.shape)


def _centerline(seg: Segmentation, shape: tuple[int, ...]) -> NeedleExtraction:
    """The sub-pixel centerline of a segmented needle, in an image of ``shape``."""
    response, path_uv, width = seg.response, seg.path_px, seg.width_px
    # the skeleton forks and bends into the corners of a blunt end; drop about a width at each
    # end, and find the true ends along the line's continuation below
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path_uv, axis=0).T))])
    trim = min(width, 0.2 * s[-1])
    core = path_uv[(s >= trim) & (s <= s[-1] - trim)]
    pts, tan = _smooth_curve(core, scale_px=max(2.0 * width, 4.0))
    half = max(1.5 * width, 3.0)
    pts = _refine_across(response, pts, tan, half)
    # the refined points are already precise: smooth only lightly, since a smoothing spline
    # straightens the ends of a bent line
    pts, _ = _smooth_curve(pts, scale_px=2.0)
    contrast = float(np.median(_sample(response, pts)))
    level = 0.5 * contrast  # a blurred edge lies at half contrast
    reach = 3.0 * width + 4.0
    fit = 3.0 * width
    centerline = _extend_end(response, pts, level, reach, fit)
    centerline = _extend_end(response, centerline[::-1], level, reach, fit)[::-1]
    h, w = shape[:2]
    # bilinear sampling fades to the outside over the last half pixel; keep the ends in the image
    centerline = np.clip(centerline, 0.0, [w - 1.0, h - 1.0])
    tip = centerline[-1]
    at_border = bool(min(tip[0], tip[1], w - 1 - tip[0], h - 1 - tip[1]) < 1.0)
    return NeedleExtraction(
        centerline_px=centerline,
        skeleton_path_px=path_uv,
        response=response,
        mask=seg.mask,
        skeleton=seg.skeleton,
        threshold=seg.threshold,
        width_px=width,
        contrast=contrast,
        tip_at_border=at_border,
    )


def _smooth_curve(points: np.ndarray, scale_px: float, step_px: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Smoothing spline through an ordered polyline, resampled every ``step_px``.

    Returns the resampled points (n, 2) and unit tangents (n, 2).
    """
    seg = np.hypot(*np.diff(points, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-9])
    points = points[keep]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    if len(points) < 5:
        t = points[-1] - points[0]
        t = t / max(np.hypot(*t), 1e-12)
        n = max(int(round(s[-1] / step_px)), 1) + 1
        grid = np.linspace(0.0, s[-1], n)
        pts = points[0] + grid[:, None] * t
        return pts, np.tile(t, (n, 1))
    # lam weighs curvature against the squared residuals of unit-spaced samples; its fourth root
    # is roughly the length (px) over which the spline averages
    lam = float(scale_px) ** 4
    su = make_smoothing_spline(s, points[:, 0], lam=lam)
    sv = make_smoothing_spline(s, points[:, 1], lam=lam)
    n = max(int(round(s[-1] / step_px)), 1) + 1
    grid = np.linspace(0.0, s[-1], n)
    pts = np.column_stack([su(grid), sv(grid)])
    tan = np.column_stack([su.derivative()(grid), sv.derivative()(grid)])
    tan /= np.maximum(np.hypot(*tan.T), 1e-12)[:, None]
    return pts, tan


def _sample(image: np.ndarray, pts: np.ndarray, outside: float | None = None) -> np.ndarray:
    """Bilinear samples of ``image`` at ``(u, v)`` points of any leading shape.

    Points outside the image take the nearest pixel's value, or ``outside`` if given.
    """
    flat = pts.reshape(-1, 2)
    mode = "nearest" if outside is None else "constant"
    cval = 0.0 if outside is None else float(outside)
    vals = ndimage.map_coordinates(image, [flat[:, 1], flat[:, 0]], order=1, mode=mode, cval=cval)
    return vals.reshape(pts.shape[:-1])


def _refine_across(response: np.ndarray, pts: np.ndarray, tan: np.ndarray, half: float) -> np.ndarray:
    """Move each point to the centroid of the needle's response across it (sub-pixel)."""
    normal = np.column_stack([-tan[:, 1], tan[:, 0]])
    offsets = np.arange(-half, half + 1e-9, 0.25)
    for _ in range(3):  # re-centre the window: the skeleton can sit a pixel off the middle
        prof = _sample(response, pts[:, None, :] + offsets[None, :, None] * normal[:, None, :])
        # only the upper half of the profile: it is the needle, not the grid lines or texture
        # crossing the window, and it is symmetric about the centre for a blurred bar
        w = np.clip(prof - 0.5 * prof.max(axis=1, keepdims=True), 0.0, None)
        total = w.sum(axis=1)
        shift = np.where(total > 0, (w * offsets).sum(axis=1) / np.maximum(total, 1e-12), 0.0)
        shift = np.clip(shift, -1.0, 1.0)
        pts = pts + shift[:, None] * normal
    return pts


def _extend_end(response: np.ndarray, pts: np.ndarray, level: float, reach: float, fit_px: float) -> np.ndarray:
    """Extend (or cut) an ordered centerline at its last point to where the response falls to ``level``.

    The search follows a quadratic fitted to the last ``fit_px`` of the line, not its tangent, so
    that a bent needle's end is not straightened. Returns the new centerline, about 1 px spaced
    at the new part, ending at the crossing (unchanged if none is found within ``reach`` inwards).
    """
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    s = s - s[-1]  # arclength up to the end, <= 0
    near = s >= -max(fit_px, 4.0)
    deg = 2 if near.sum() >= 5 else 1
    cu = np.polyfit(s[near], pts[near, 0], deg)
    cv = np.polyfit(s[near], pts[near, 1], deg)
    taus = np.arange(0.0, reach + 1e-9, 0.25)

    def along(t: np.ndarray) -> np.ndarray:
        return np.column_stack([np.polyval(cu, t), np.polyval(cv, t)])

    # nothing beyond the image border: a needle cut by the border ends there
    prof = _sample(response, along(taus), outside=0.0)
    outward = prof[0] >= level
    if not outward:  # already past the end: walk back onto the needle
        prof = _sample(response, along(-taus), outside=0.0)
        hits = np.flatnonzero(prof >= level)
    else:
        hits = np.flatnonzero(prof < level)
    if hits.size == 0:
        if not outward:
            return pts
        cross = float(taus[-1])
    else:
        i = int(hits[0])
        # linear interpolation of the crossing between samples i-1 and i
        f = (prof[i - 1] - level) / (prof[i - 1] - prof[i])
        cross = float(taus[i - 1] + f * (taus[i] - taus[i - 1]))
    if outward:
        t = np.append(np.arange(1.0, cross, 1.0), cross) if cross > 0 else np.empty(0)
        return np.vstack([pts, along(t)])
    keep = s < -cross
    return np.vstack([pts[keep], along(np.array([-cross]))])
