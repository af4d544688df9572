"""Segmentation: the needle's region, its skeleton and the skeleton's ordered longest path.

The needle is a dark (or bright), thin, elongated structure: a morphological top-hat gives its
contrast above the local background, a threshold and an opening its region, and the skeleton's
longest path (gaps bridged, spurs dropped) its course through the image, in pixels.
:mod:`.centerline` refines that path to a sub-pixel centerline.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from skimage.filters import threshold_multiotsu, threshold_otsu
from skimage.morphology import skeletonize

from ..errors import InputFileError


@dataclass(frozen=True)
class Segmentation:
    """The needle's region in one image, at pixel resolution.

    Attributes
    ----------
    response : ndarray (H, W) float32
        Dark-structure response (black top-hat of the image, white top-hat for a bright needle),
        grey levels.
    threshold : float
        Threshold applied to ``response``, grey levels.
    mask : ndarray (H, W) bool
        The cleaned needle region (all parts joined into the path).
    skeleton : ndarray (H, W) bool
        Morphological skeleton of ``mask``.
    path_px : ndarray (m, 2)
        The skeleton's longest path ``(u, v)``, ordered from the insertion side to the tip.
    width_px : float
        Needle width estimated from the mask, pixels.
    """

    response: np.ndarray
    threshold: float
    mask: np.ndarray
    skeleton: np.ndarray
    path_px: np.ndarray
    width_px: float


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _skeleton_graph(skeleton: np.ndarray) -> tuple[np.ndarray, sparse.csr_matrix]:
    """Skeleton pixels (row, col) and their 8-neighbour graph weighted by pixel distance."""
    rc = np.argwhere(skeleton)
    index = -np.ones(skeleton.shape, dtype=np.int64)
    index[rc[:, 0], rc[:, 1]] = np.arange(len(rc))
    h, w = skeleton.shape
    rows, cols, wts = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r2, c2 = rc[:, 0] + dr, rc[:, 1] + dc
        ok = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
        a = np.flatnonzero(ok)
        b = index[r2[ok], c2[ok]]
        keep = b >= 0
        rows.append(a[keep])
        cols.append(b[keep])
        wts.append(np.full(int(keep.sum()), math.hypot(dr, dc)))
    n = len(rc)
    g = sparse.coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    return rc, g.tocsr()


def _longest_path(graph: sparse.csr_matrix, nodes: np.ndarray) -> np.ndarray:
    """Node indices of the longest shortest path in the connected node set (two sweeps)."""
    start = nodes[0]
    d = csgraph.dijkstra(graph, directed=False, indices=start)
    a = int(np.argmax(np.where(np.isfinite(d), d, -1)))
    d, pred = csgraph.dijkstra(graph, directed=False, indices=a, return_predecessors=True)
    b = int(np.argmax(np.where(np.isfinite(d), d, -1)))
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    return np.array(path[::-1])


def segment_needle(
    grey: np.ndarray,
    *,
    threshold: float | None,
    background_radius_px: int,
    opening_radius_px: int,
    min_area_px: int,
    max_gap_px: float,
    min_length_px: float,
    min_path_fraction: float,
    origin_px: Sequence[float] | None,
    axis_deg: float | None,
    bright: bool,
    source: str,
) -> Segmentation:
    """The needle's region and ordered skeleton path in a 2D float32 grey image.

    The parameters are those of :func:`~needleshape.imaging.extract_needle`, which documents them.

    Raises
    ------
    InputFileError
        If there is no needle, or more than one separate dark region.
    """
    # dark-structure response: closing minus image, i.e. how much darker a pixel is than the
    # background around it; removes illumination gradients and the phantom's slow texture
    kind = "bright" if bright else "dark"
    op = cv2.MORPH_TOPHAT if bright else cv2.MORPH_BLACKHAT
    response = cv2.morphologyEx(grey, op, _disk(int(background_radius_px)))
    response = cv2.GaussianBlur(response, (0, 0), 1.0)
    options = dict(
        opening_radius_px=opening_radius_px,
        min_area_px=min_area_px,
        max_gap_px=max_gap_px,
        min_length_px=min_length_px,
        min_path_fraction=min_path_fraction,
        origin_px=origin_px,
        axis_deg=axis_deg,
        kind=kind,
        source=source,
    )
    if threshold is not None:
        return _segment_at_threshold(response, float(threshold), **options)
    # automatic: Otsu's threshold splits the needle from the background, unless the phantom's grid
    # is dark and wide enough to land on the needle's side; the upper threshold of a three-class
    # Otsu (background, grid, needle) is the second try
    try:
        return _segment_at_threshold(response, float(threshold_otsu(response)), **options)
    except InputFileError as first:
        try:
            upper = float(threshold_multiotsu(response, classes=3)[1])
        except ValueError:  # fewer than three grey levels: nothing more to try
            raise first from None
        try:
            return _segment_at_threshold(response, upper, **options)
        except InputFileError:
            raise first from None


def _segment_at_threshold(
    response: np.ndarray,
    threshold: float,
    *,
    opening_radius_px: int,
    min_area_px: int,
    max_gap_px: float,
    min_length_px: float,
    min_path_fraction: float,
    origin_px: Sequence[float] | None,
    axis_deg: float | None,
    kind: str,
    source: str,
) -> Segmentation:
    """:func:`segment_needle` for one threshold of the response."""
    mask = (response > threshold).astype(np.uint8)
    if opening_radius_px > 0:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _disk(int(opening_radius_px)))
    n_lab, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    big = [i for i in range(1, n_lab) if stats[i, cv2.CC_STAT_AREA] >= min_area_px]
    if not big:
        raise InputFileError(
            f"{source}: no needle found (no {kind} region of at least {min_area_px} px above threshold {threshold:.1f})"
        )
    mask = np.isin(labels, big)
    skeleton = skeletonize(mask)
    rc, graph = _skeleton_graph(skeleton)
    comp = labels[rc[:, 0], rc[:, 1]]
    degree = np.diff(graph.tocsr().indptr) + np.diff(graph.T.tocsr().indptr)
    ends = np.flatnonzero(degree <= 1)
    # bridge gaps: join the closest ends of two pieces when they are within max_gap_px
    parent = {c: c for c in big}

    def find(c: int) -> int:
        while parent[c] != c:
            c = parent[c]
        return c

    extra_r, extra_c, extra_w = [], [], []
    for i, ci in enumerate(big):
        ei = ends[comp[ends] == ci]
        for cj in big[i + 1 :]:
            ej = ends[comp[ends] == cj]
            if ei.size == 0 or ej.size == 0:
                continue
            d = np.hypot(*(rc[ei][:, None, :] - rc[ej][None, :, :]).transpose(2, 0, 1))
            k = np.unravel_index(np.argmin(d), d.shape)
            if d[k] <= max_gap_px:
                extra_r.append(ei[k[0]])
                extra_c.append(ej[k[1]])
                extra_w.append(float(d[k]))
                parent[find(cj)] = find(ci)
    groups: dict[int, list[int]] = {}
    for c in big:
        groups.setdefault(find(c), []).append(c)
    if len(groups) > 1:
        areas = sorted((int(sum(stats[c, cv2.CC_STAT_AREA] for c in g)) for g in groups.values()), reverse=True)
        raise InputFileError(
            f"{source}: found {len(groups)} separate {kind} regions ({', '.join(f'{a} px' for a in areas[:4])}); "
            f"expected one needle - crop the image, raise the threshold or min_area_px"
        )
    if extra_r:
        n = graph.shape[0]
        graph = graph + sparse.coo_matrix((extra_w, (extra_r, extra_c)), shape=(n, n)).tocsr()
    path = _longest_path(graph, np.arange(len(rc)))
    path_uv = rc[path][:, ::-1].astype(np.float64)
    length = float(np.sum(np.hypot(*np.diff(path_uv, axis=0).T)))
    # a needle's skeleton is one path with short spurs; a network (the phantom's grid caught by a
    # low threshold) or a blob's skeleton is not
    on_path = len(path) / len(rc)
    if on_path < min_path_fraction:
        raise InputFileError(
            f"{source}: no needle found (the {kind} region above threshold {threshold:.1f} is a network, "
            f"its longest path holds {100 * on_path:.0f}% of its skeleton); set the threshold"
        )
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    # the distance from a bar's middle pixel to the nearest background pixel is (width + 1) / 2
    width = max(float(2.0 * np.median(dist[rc[path, 0], rc[path, 1]])) - 1.0, 1.0)
    if length < max(min_length_px, 3.0 * width):
        raise InputFileError(
            f"{source}: no needle found (the {kind} region is {length:.0f} px long and {width:.0f} px "
            f"wide; a needle is long and thin)"
        )
    # order from the insertion side to the tip
    if axis_deg is not None:
        a = math.radians(float(axis_deg))
        along = path_uv @ np.array([math.cos(a), -math.sin(a)])
        if along[-1] < along[0]:
            path_uv = path_uv[::-1]
    elif origin_px is not None:
        o = np.asarray(origin_px, dtype=float)
        if np.hypot(*(path_uv[-1] - o)) < np.hypot(*(path_uv[0] - o)):
            path_uv = path_uv[::-1]
    return Segmentation(
        response=response, threshold=threshold, mask=mask, skeleton=skeleton, path_px=path_uv, width_px=width
    )
