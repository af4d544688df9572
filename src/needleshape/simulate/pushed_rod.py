"""Truth model F: the pushed rod, held by a compliant entry and compressed by the insertion's axial forces.

Truth models A-E clamp the needle at the insertion point at the nominal angle and load it only laterally. A real
insertion differs in two ways that both act on the whole shaft:

* **the entry gives**: the guide (its bushing's clearance taken up elastically, the holder's compliance, the give
  of the tissue's surface) holds the base with finite rotational and lateral stiffness, so the base tilts and
  shifts the way the shaft bends, by the base's moment and force over the springs'
  (:class:`~needleshape.simulate.kirchhoff_rod.CompliantEntry`): the base's angle is not the nominal theta0;
* **the needle is pushed**: friction along the inserted shaft and the cutting force at the tip act along the
  needle, against the insertion (:class:`~needleshape.simulate.kirchhoff_rod.AxialLoad`), and compress it; on a
  bent shaft the compression's moment about the deflected centreline (P-delta) adds to the bending, while the
  loads' own lateral components (they follow the needle's axis) push back against it: for these follower loads
  the net is a slight straightening and a changed moment along the shaft, where a dead load would amplify.

The shaft is model A's geometrically exact Kirchhoff rod (:func:`~needleshape.simulate.kirchhoff_rod.solve_rod`,
quasi-static and memoryless: one boundary-value problem at the final depth) in model A's tissue, with both.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import NeedleShapeError
from ..rod import rot_x
from ._geometry import _rot_z, _step
from .kirchhoff_rod import (AxialLoad, CompliantEntry, RestPath, RodSimulation,
                            _bevel_channel, _check_stiffness, solve_rod)
from .physical_tissue import Insertion, Tissue


@dataclass(frozen=True, eq=False)
class PushedRodSimulation(RodSimulation):
    """A Kirchhoff rod held by a compliant entry and compressed by the insertion (truth model F).

    The same attributes as :class:`~needleshape.simulate.kirchhoff_rod.RodSimulation`, so
    :func:`~needleshape.simulate.readings.grating_curvatures`, :func:`~needleshape.simulate.ground_truth.truth_3d`
    and :func:`~needleshape.simulate.ground_truth.image_truth` take it, plus the entry and the axial loads.

    Attributes
    ----------
    depth_mm, s_mm, positions_mm, frames, curvature, force_n, moment_nmm, theta0_rad, tissue, nodes
        As :class:`~needleshape.simulate.kirchhoff_rod.RodSimulation`; ``theta0_rad`` is the nominal one.
    entry : CompliantEntry
    axial : AxialLoad
    base_tilt_rad : ndarray, shape (3,)
        The base's rotation vector relative to the nominal base frame, in that frame (rad; torsion 0): ``R(0) =
        G exp([base_tilt]x)``.
    compression_n : ndarray, shape (N,)
        Axial compression ``-n(s) . R(s) e3`` (N) on the output grid.
    """

    entry: CompliantEntry
    axial: AxialLoad
    base_tilt_rad: np.ndarray
    compression_n: np.ndarray

    @property
    def base_shift_mm(self) -> np.ndarray:
        """Where the base is, r(0) (mm, insertion frame), shape (3,); the clamp's is 0."""
        return self.positions_mm[0]


def entry_arc(stiffness: Sequence[float], curvature_body_per_mm: Sequence[float], length_mm: float,
              entry: CompliantEntry, theta0_rad: float = 0.0, *, ds_mm: float = 0.1) -> RestPath:
    """The arc a bevel of constant body curvature cuts from a compliant entry (the channel of F's path-following).

    Cutting an arc, the shaft carries the bevel's moment ``B w`` everywhere and no force, so the entry tilts the
    base by ``phi = (m_x, m_y, 0) / k_theta`` and the arc leaves the insertion point at ``Rot_x(theta0) exp([phi]x)``
    rather than along the nominal guide; that arc, under the bevel's moment at the tip and no axial load, is an
    exact equilibrium of :func:`solve_pushed_rod`.

    Parameters
    ----------
    stiffness : sequence of 3 floats
        [EI, EI, GJ] (N mm^2).
    curvature_body_per_mm : sequence of 3 floats
        The arc's body curvature w (1/mm).
    length_mm : float
        Length of the arc (mm); beyond it the path goes on straight.
    entry : CompliantEntry
    theta0_rad : float
        The guide's nominal misalignment (rad).
    ds_mm : float
        Spacing of the path's points (mm).

    Returns
    -------
    RestPath
    """
    b = np.asarray(stiffness, float).reshape(3)
    w = np.asarray(curvature_body_per_mm, float).reshape(3)
    m = b * w
    tilt = np.array([m[0], m[1], 0.0]) / entry.rotational_nmm_per_rad
    return RestPath.arc(rot_x(theta0_rad) @ _step(tilt, 1.0)[0], w, length_mm, ds_mm=ds_mm)


def solve_pushed_rod(stiffness: Sequence[float], depth_mm: float, tissue: Tissue | None = None,
                     insertion: Insertion | None = None, *, entry: CompliantEntry, axial: AxialLoad,
                     rotations=None, channel_curvature_per_mm: float | None = None,
                     channel_length_mm: float | None = None, ds_mm: float = 0.25,
                     tol: float = 1e-6) -> PushedRodSimulation:
    """Truth model F: model A's rod in tissue, held by a compliant entry and pushed against axial forces.

    The needle is the inextensible, unshearable Kirchhoff rod of :func:`~needleshape.simulate.kirchhoff_rod.solve_rod`
    (any deflection) loaded by ``tissue`` as in model A (a distributed load towards the bevel side, a Winkler
    foundation towards the nominal guide's axis, the bevel force at the tip; each per layer, times the
    insertion's load scale), but

    * its base is held by the springs of ``entry`` instead of a clamp: ``r(0) = G (n_x, n_y, 0) / k_delta``,
      ``R(0) = G exp([phi]x)``, ``phi = (m_x, m_y, 0) / k_theta``, with the base's force and moment in the nominal
      base frame ``G = Rot_x(theta0) Rot_z(alpha(L))``;
    * friction ``-mu R e3`` per unit length along the shaft and the cutting force ``-F_c R(L) e3`` at the tip
      (``axial``) compress it.

    In the path-following families (``channel_curvature_per_mm``) the foundation pulls the shaft towards the
    channel the bevel cut instead: the arc of that curvature towards the bevel side, cut from the tilted entry
    (:func:`entry_arc`, up to ``channel_length_mm``: a rotation's depth), and the bevel's moment ``EI kappa
    (cos phi, -sin phi, 0)`` acts at the tip, as model A's path-following. Without axial loads the shaft then
    lies on the channel exactly.

    Quasi-static and memoryless (as model A): the shape at depth L is one boundary-value problem at L.

    Parameters
    ----------
    stiffness : sequence of 3 floats
        [EI, EI, GJ] (N mm^2).
    depth_mm : float
        Insertion depth L (mm).
    tissue : Tissue, optional
        Model A's loads per layer; None: no tissue.
    insertion : Insertion, optional
        theta0 (nominal), bevel angle phi, per-layer load scale (of the tissue's loads, not of the axial ones).
    entry : CompliantEntry
        The guide's hold of the base.
    axial : AxialLoad
        Friction along the shaft and the cutting force at the tip.
    rotations : needleshape.tissue.Rotations, optional
        Needle rotations during the insertion (as model A's): they turn the tissue's load and the base frame.
    channel_curvature_per_mm : float, optional
        The bevel's curvature kappa (1/mm, >= 0) of the path-following channel; None: no channel.
    channel_length_mm : float, optional
        Length of the channel's arc (default: the depth).
    ds_mm, tol : float
        Output grid spacing (mm) and collocation tolerance (:func:`~needleshape.simulate.kirchhoff_rod.solve_rod`).

    Returns
    -------
    PushedRodSimulation

    Raises
    ------
    NeedleShapeError
        On bad input (a missing or wrong entry or axial load, a negative or non-finite channel curvature or length,
        those of :func:`~needleshape.simulate.kirchhoff_rod.solve_rod`) or if the rod does not converge even with
        load continuation (loads too large).
    """
    if not isinstance(entry, CompliantEntry) or not isinstance(axial, AxialLoad):
        raise NeedleShapeError(f"simulation: truth model F needs a CompliantEntry and an AxialLoad, got "
                               f"{type(entry).__name__} and {type(axial).__name__}")
    b = _check_stiffness(stiffness)
    ins = insertion or Insertion()
    rest, tip_m = _bevel_channel(b, ins, channel_curvature_per_mm, channel_length_mm, depth_mm,
                                 lambda w, cut_to: entry_arc(b, w, cut_to, entry, ins.theta0_rad))
    sim = solve_rod(b, depth_mm, tissue, ins, tip_moment_body_nmm=tip_m, rotations=rotations, rest_path=rest,
                    entry=entry, axial=axial, ds_mm=ds_mm, tol=tol)
    # the base's tilt, read back from the solved frame: G^T R(0) = exp([tilt]x)
    has_rot = rotations is not None and len(rotations) > 0
    g = rot_x(ins.theta0_rad) @ _rot_z(float(rotations.angle_at(float(depth_mm))) if has_rot else 0.0)
    tilt = Rotation.from_matrix(g.T @ sim.frames[0]).as_rotvec()
    compression = -np.einsum("ki,ki->k", sim.force_n, sim.frames[:, :, 2])
    return PushedRodSimulation(**sim.fields(), entry=entry, axial=axial, base_tilt_rad=tilt, compression_n=compression)
