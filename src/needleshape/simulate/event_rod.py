"""Truth model E: the event rod, a Kirchhoff rod held on a cut path with localized tissue events.

Membranes, fascia and stiff inclusions turn the cutting tip (:class:`TissueEvent`), so that the path it cut has
local turns; the rod of :func:`~needleshape.simulate.kirchhoff_rod.solve_rod` is held on that path by the
tissue's foundation, with the bevel's moment at the tip, and its curvature has localized features around each
event.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from ..errors import NeedleShapeError
from ..rod import rot_x
from ._geometry import _step
from .kirchhoff_rod import RestPath, RodSimulation, _check_stiffness, solve_rod
from .physical_tissue import Insertion, Tissue, TissueLayer, _check_layers, _layer_scale, _smooth_layers


@dataclass(frozen=True)
class TissueEvent:
    """A localized tissue event that turns the cutting tip: a membrane, a fascia or a stiff inclusion.

    A bevel tip that meets a membrane or fascia obliquely slides along it before it punctures it, and one
    that meets a stiff inclusion (a vessel wall, a calcification, a gland) glances off it: either way the
    tip's heading turns by a small angle over a short length, and the path it cuts has a localized turn.
    The turn's curvature is a raised-cosine bump of integral ``angle_rad`` on
    ``depth_mm <= s <= depth_mm + length_mm``; its axis is ``(cos psi, sin psi, 0)`` in the cut path's
    untwisted (parallel-transported) frame, which starts as the guide frame ``Rot_x(theta0)``.

    Attributes
    ----------
    depth_mm : float
        Arclength along the cut path where the turn starts (mm, >= 0).
    angle_rad : float
        Heading change (rad, 0 <= angle < pi / 2).
    direction_rad : float
        psi, the turn's axis about the needle (rad; psi = 0 turns about x, bending towards -y).
    length_mm : float
        Length over which the heading turns (mm, > 0): the membrane's contact length.
    """

    depth_mm: float
    angle_rad: float
    direction_rad: float
    length_mm: float

    def __post_init__(self) -> None:
        vals = (self.depth_mm, self.angle_rad, self.direction_rad, self.length_mm)
        if not all(isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v) for v in vals):
            raise NeedleShapeError(f"tissue event: depth, angle, direction and length must be finite numbers, got {vals!r}")
        if not (self.depth_mm >= 0 and 0 <= self.angle_rad < 0.5 * math.pi and self.length_mm > 0):
            raise NeedleShapeError(f"tissue event: need depth >= 0 mm, 0 <= angle < pi/2 and length > 0 mm, got "
                                   f"depth {self.depth_mm!r}, angle {self.angle_rad!r}, length {self.length_mm!r}")

    def curvature(self, s_mm: np.ndarray) -> np.ndarray:
        """The turn's curvature vector at arclengths ``s_mm`` (1/mm), shape (len(s), 3), untwisted frame."""
        s = np.atleast_1d(np.asarray(s_mm, float))
        x = (s - self.depth_mm) / self.length_mm
        mag = np.where((x >= 0) & (x <= 1), self.angle_rad / self.length_mm * (1.0 - np.cos(2.0 * math.pi * x)), 0.0)
        return mag[:, None] * np.array([math.cos(self.direction_rad), math.sin(self.direction_rad), 0.0])


def random_events(rng: np.random.Generator, depth_mm: float, *, rate_per_mm: float = 1.0 / 30.0,
                  angle_deg: tuple[float, float] = (1.0, 4.0), length_mm: tuple[float, float] = (1.0, 3.0)
                  ) -> tuple[TissueEvent, ...]:
    """Tissue events met on an insertion of ``depth_mm``: a Poisson process along the depth.

    Parameters
    ----------
    rng : numpy.random.Generator
    depth_mm : float
        Insertion depth (mm); the events start uniformly in [0, depth).
    rate_per_mm : float
        Mean number of events per mm of depth (default: one per 30 mm).
    angle_deg : (float, float)
        Uniform range of each event's heading change (deg).
    length_mm : (float, float)
        Uniform range of each event's length (mm).

    Returns
    -------
    tuple of TissueEvent
        Sorted by depth; each turns about a uniformly random axis ``psi``.
    """
    lo_a, hi_a = (float(x) for x in angle_deg)
    lo_l, hi_l = (float(x) for x in length_mm)
    if not (math.isfinite(depth_mm) and depth_mm > 0 and math.isfinite(rate_per_mm) and rate_per_mm >= 0
            and 0 <= lo_a <= hi_a < 90 and 0 < lo_l <= hi_l and math.isfinite(hi_l)):
        raise NeedleShapeError(f"tissue events: need depth > 0, rate >= 0, 0 <= angles < 90 deg and lengths > 0 "
                               f"(ranges low <= high), got {depth_mm!r}, {rate_per_mm!r}, {angle_deg!r}, {length_mm!r}")
    if rate_per_mm * depth_mm > 1e4:
        raise NeedleShapeError(f"tissue events: {rate_per_mm * depth_mm:.3g} events expected; at most 1e4")
    n = int(rng.poisson(rate_per_mm * depth_mm))
    depths = np.sort(rng.uniform(0.0, depth_mm, n))
    angles = np.radians(rng.uniform(lo_a, hi_a, n))
    psi = rng.uniform(0.0, 2.0 * math.pi, n)
    lengths = rng.uniform(lo_l, hi_l, n)
    return tuple(TissueEvent(float(d), float(a), float(p), float(ell)) for d, a, p, ell in zip(depths, angles, psi, lengths))


def event_cut_path(depth_mm: float, curvature_per_mm: Sequence[float], tissue: Tissue | None = None,
                   insertion: Insertion | None = None, *, events: Sequence[TissueEvent] = (), rotations=None,
                   ds_mm: float = 0.1) -> RestPath:
    """The path a bevel tip cuts through layered tissue with localized events (truth model E's channel).

    The path starts at the insertion point along the guide, ``C(0) = Rot_x(theta0)``, and its body
    curvature in its untwisted frame C(s) is

        u(s) = k(z) Rot_z(alpha(s)) (cos phi, -sin phi, 0) + sum_i u_i(s),

    the bevel's curvature ``k = curvature_per_mm * insertion.load_scale`` of the layer at the path's depth
    z (blended over ``transition_mm``), turned by the bevel angle phi and the rotations alpha made before
    the tip cut s, plus each event's turn (:meth:`TissueEvent.curvature`). Integrated exactly step by step
    for the curvature at each step's midpoint (second order in ``ds_mm``).

    Parameters
    ----------
    depth_mm : float
        Length of the path (mm).
    curvature_per_mm : sequence of float
        Bevel curvature per tissue layer (1/mm, >= 0).
    tissue : Tissue, optional
        Layer boundaries (slabs in z); None: one layer.
    insertion : Insertion, optional
        theta0, bevel angle and per-layer scale of the curvature.
    events : sequence of TissueEvent
    rotations : needleshape.tissue.Rotations, optional
        Needle rotations during the insertion: they turn the bevel's curvature.
    ds_mm : float
        Integration step and spacing of the returned path (mm).

    Returns
    -------
    RestPath
        Points and unit tangents, insertion frame, every ``ds_mm`` (the last step shorter) to ``depth_mm``.
    """
    if not (isinstance(depth_mm, (int, float, np.floating, np.integer)) and math.isfinite(depth_mm) and depth_mm > 0):
        raise NeedleShapeError(f"simulation: insertion depth must be > 0 mm, got {depth_mm!r}")
    if not (math.isfinite(ds_mm) and 0 < ds_mm):
        raise NeedleShapeError(f"simulation: path step must be > 0 mm, got {ds_mm!r}")
    if depth_mm / ds_mm > 1e6:
        raise NeedleShapeError(f"simulation: {depth_mm / ds_mm:.3g} path steps; use a larger step")
    ins = insertion or Insertion()
    n_layers = 1 if tissue is None else len(tissue.layers)
    k_layer = _check_layers(curvature_per_mm, n_layers, "path curvature")
    k_layer = k_layer * _layer_scale(ins, n_layers)
    events = tuple(events)
    if not all(isinstance(e, TissueEvent) for e in events):
        raise NeedleShapeError("simulation: events must be TissueEvent objects")
    has_rot = rotations is not None and len(rotations) > 0
    phi = ins.bevel_angle_rad
    bevel = np.array([math.cos(phi), -math.sin(phi), 0.0])
    n = max(1, int(math.ceil(depth_mm / ds_mm - 1e-9)))
    s = np.minimum(np.arange(n + 1) * ds_mm, float(depth_mm))
    mid = 0.5 * (s[:-1] + s[1:])
    turn = np.zeros((n, 3))
    for e in events:
        turn += e.curvature(mid)
    alpha = np.asarray(rotations.angle_at(mid), float) if has_rot else np.zeros(n)
    bevel_mid = np.column_stack([np.cos(alpha) * bevel[0] - np.sin(alpha) * bevel[1],
                                 np.sin(alpha) * bevel[0] + np.cos(alpha) * bevel[1], np.zeros(n)])
    c = rot_x(ins.theta0_rad)
    r = np.zeros(3)
    pos = np.empty((n + 1, 3))
    tan = np.empty((n + 1, 3))
    pos[0], tan[0] = r, c[:, 2]
    for i in range(n):
        h = float(s[i + 1] - s[i])
        z_mid = np.array([r[2] + 0.5 * h * c[2, 2]])
        k = _smooth_layers(tissue, k_layer, z_mid)[0] if tissue is not None else k_layer[0]
        rot, disp = _step(k * bevel_mid[i] + turn[i], h)
        r = r + c @ disp
        c = c @ rot
        pos[i + 1], tan[i + 1] = r, c[:, 2]
    return RestPath(s, pos, tan)


@dataclass(frozen=True, eq=False)
class EventRodSimulation(RodSimulation):
    """A Kirchhoff rod held on a cut path with localized tissue events (truth model E).

    The same attributes as :class:`RodSimulation`, so :func:`grating_curvatures`, :func:`truth_3d` and
    :func:`image_truth` take it, plus the cut path and the events.

    Attributes
    ----------
    depth_mm, s_mm, positions_mm, frames, curvature, force_n, moment_nmm, theta0_rad, tissue, nodes
        As :class:`RodSimulation`.
    cut_path : RestPath
        The path the tip cut (:func:`event_cut_path`), where the tissue holds the shaft.
    events : tuple of TissueEvent
    """

    cut_path: RestPath
    events: tuple


def solve_event_rod(stiffness: Sequence[float], depth_mm: float, foundation_n_per_mm2: Sequence[float],
                    curvature_per_mm: Sequence[float], tissue: Tissue | None = None,
                    insertion: Insertion | None = None, *, events: Sequence[TissueEvent] = (), rotations=None,
                    path_ds_mm: float = 0.1, ds_mm: float = 0.25, tol: float = 1e-6) -> EventRodSimulation:
    """Truth model E: an elastic rod held on a cut path that localized tissue events turned.

    The bevel tip cuts a path of the layer's bevel curvature, and membranes, fascia and stiff inclusions
    it meets turn it locally (:class:`TissueEvent`, :func:`event_cut_path`). The needle is the
    geometrically exact Kirchhoff rod of :func:`solve_rod`, clamped in the guide (``R(0) =
    Rot_x(theta0) Rot_z(alpha(L))``), held on the cut path by the tissue's Winkler foundation k of each
    layer (the point at arclength s towards the path's point at s, laterally), with the bevel's moment
    ``EI k(z_tip) (cos phi, -sin phi, 0)`` (body frame) at the tip, which keeps the tip on the
    curvature it cuts; no other load. Memoryless given the path: the rod is solved once, at the final
    depth (:func:`solve_rod` with the path as its ``rest_path``).

    Without events in one layer the cut path is a circular arc of curvature k and the rod lies on it
    exactly (the arc is in equilibrium: its moment is the tip's everywhere and the foundation does not
    load it). An event makes the rest path turn within ``length_mm``; the rod cannot, and smooths the
    turn over its elastic length ``(4 EI / k)^(1/4)`` (40 mm for the paper's needle at k = 0.01
    N/mm^2), with the decaying oscillation of a beam on an elastic foundation: the curvature has
    localized features of either sign around each event.

    Parameters
    ----------
    stiffness : sequence of 3 floats
        [EI, EI, GJ] (N mm^2).
    depth_mm : float
        Insertion depth L (mm).
    foundation_n_per_mm2 : sequence of float
        Winkler foundation k per tissue layer (N/mm^2), not scaled by the insertion's load scale.
    curvature_per_mm : sequence of float
        Bevel curvature per tissue layer (1/mm), multiplied by ``insertion.load_scale``.
    tissue : Tissue, optional
        Layer boundaries, transition width and name (its loads are not used); None: one layer.
    insertion : Insertion, optional
        theta0, bevel angle and per-layer scale of the curvature.
    events : sequence of TissueEvent
        The events on the cut path (:func:`random_events` draws them).
    rotations : needleshape.tissue.Rotations, optional
        Needle rotations during the insertion: they turn the bevel's curvature in the cut path; the
        bevel's moment turns with the needle.
    path_ds_mm : float
        Step of the cut path (mm; its error is second order in it).
    ds_mm : float
        Spacing of the output grid (mm).
    tol : float
        Relative collocation tolerance of the rod (:func:`solve_rod`).

    Returns
    -------
    EventRodSimulation

    Raises
    ------
    NeedleShapeError
        On a non-positive depth or stiffness, wrong per-layer counts, negative or non-finite values,
        events that are not :class:`TissueEvent`, or a rod that does not converge.
    """
    b = _check_stiffness(stiffness)
    ins = insertion or Insertion()
    n_layers = 1 if tissue is None else len(tissue.layers)
    k_found = _check_layers(foundation_n_per_mm2, n_layers, "foundation stiffness")
    cut = event_cut_path(depth_mm, curvature_per_mm, tissue, ins, events=events, rotations=rotations, ds_mm=path_ds_mm)
    k_path = _check_layers(curvature_per_mm, n_layers, "path curvature") * _layer_scale(ins, n_layers)
    if tissue is None:
        base = Tissue("none", (TissueLayer("none", math.inf, 0.0, float(k_found[0]), 0.0),))
    else:
        base = tissue
    rod_tissue = replace(base, layers=tuple(replace(layer, distributed_load_n_per_mm=0.0, bevel_force_n=0.0,
                                                    foundation_n_per_mm2=float(k)) for layer, k in zip(base.layers, k_found)))
    z_tip = np.array([float(cut.positions_mm[-1, 2])])
    k_tip = _smooth_layers(rod_tissue, k_path, z_tip)[0] if tissue is not None else float(k_path[0])
    phi = ins.bevel_angle_rad
    tip_m = b[0] * k_tip * np.array([math.cos(phi), -math.sin(phi), 0.0])
    rod_ins = Insertion(theta0_rad=ins.theta0_rad, bevel_angle_rad=phi, load_scale=np.ones(n_layers))
    sim = solve_rod(b, depth_mm, rod_tissue, rod_ins, tip_moment_body_nmm=tip_m, rotations=rotations,
                    rest_path=cut, ds_mm=ds_mm, tol=tol)
    return EventRodSimulation(depth_mm=sim.depth_mm, s_mm=sim.s_mm, positions_mm=sim.positions_mm, frames=sim.frames,
                              curvature=sim.curvature, force_n=sim.force_n, moment_nmm=sim.moment_nmm,
                              theta0_rad=sim.theta0_rad, tissue=base.name, nodes=sim.nodes, cut_path=cut,
                              events=tuple(events))
