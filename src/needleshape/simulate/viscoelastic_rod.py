"""Truth model G: the rod in strain-stiffening tissue that relaxes after the tip has cut it.

The elastic truth models A and C-F hold the needle with linear springs whose stiffness at a depth does not depend on
when the tissue there was cut (B is kinematic). Soft tissue and its phantoms are neither linear nor elastic, and two
of their properties act on every insertion:

* **strain stiffening**: the tissue's force grows faster than linearly with its deformation (the exponential
  stress-strain laws of soft tissue), so the foundation is stiffer where the shaft is displaced more and the
  curvature profile's shape, not only its size, changes with the load;
* **stress relaxation**: at a held deformation the tissue's force decays over seconds, so the springs holding the
  shaft cut early are softer than those near the tip, which cut its tissue just now (history dependence, though the
  tissue is homogeneous).

Together they are Fung's quasi-linear viscoelasticity (a reduced relaxation function of the tissue's age times a
nonlinear elastic response): :class:`~needleshape.simulate.kirchhoff_rod.ViscoelasticFoundation`. The shaft is model
A's geometrically exact Kirchhoff rod (:func:`~needleshape.simulate.kirchhoff_rod.solve_rod`) in model A's tissue
with that foundation: one boundary-value problem at the final depth, in which the tissue's age is the arclength
behind the tip.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import NeedleShapeError
from ..rod import rot_x
from .kirchhoff_rod import (RodSimulation, ViscoelasticFoundation, _bevel_channel,
                            _check_stiffness, solve_rod)
from .physical_tissue import Insertion, Tissue


@dataclass(frozen=True, eq=False)
class ViscoelasticRodSimulation(RodSimulation):
    """A Kirchhoff rod held by a strain-stiffening, relaxing foundation (truth model G).

    A :class:`~needleshape.simulate.kirchhoff_rod.RodSimulation` (the readings and ground-truth functions take it)
    with the foundation and what it did along the shaft.

    Attributes
    ----------
    (those of RodSimulation)
        The solved rod.
    foundation : ViscoelasticFoundation
    displacement_mm : ndarray, shape (N,)
        |v(s)|: the shaft's lateral distance from where the tissue holds it (the guide's axis or the channel), mm.
    modulus_factor : ndarray, shape (N,)
        The foundation's secant modulus over the layer's nominal k, ``g(L - s) (1 + |v|^2 / d0^2)``.
    """

    foundation: ViscoelasticFoundation
    displacement_mm: np.ndarray
    modulus_factor: np.ndarray


def solve_viscoelastic_rod(stiffness: Sequence[float], depth_mm: float, tissue: Tissue | None = None,
                           insertion: Insertion | None = None, *, foundation: ViscoelasticFoundation,
                           rotations=None, channel_curvature_per_mm: float | None = None,
                           channel_length_mm: float | None = None, ds_mm: float = 0.25,
                           tol: float = 1e-6) -> ViscoelasticRodSimulation:
    """Truth model G: model A's rod in tissue whose foundation stiffens with the displacement and relaxes with age.

    The needle is the inextensible, unshearable Kirchhoff rod of :func:`~needleshape.simulate.kirchhoff_rod.solve_rod`
    (any deflection, clamped at the insertion point with ``R(0) = Rot_x(theta0) Rot_z(alpha(L))``, free at the tip)
    loaded as in model A (a distributed load towards the bevel side, the bevel force at the tip, each per layer times
    the insertion's load scale), but its Winkler foundation pulls with

        f = -k g(L - s) (1 + |v|^2 / d0^2) v,   g(a) = r + (1 - r) exp(-a / ell)

    (``foundation``): v is the lateral displacement from the guide's axis (model A's tissue at rest) or, in the
    path-following families (``channel_curvature_per_mm``), from the arc the bevel cut (model A's channel; the bevel's
    moment ``EI kappa (cos phi, -sin phi, 0)`` at the tip). An arc on its channel under the bevel's moment alone is
    displaced nowhere, so it stays an exact equilibrium whatever the foundation.

    Parameters
    ----------
    stiffness : sequence of 3 floats
        The needle's [EI, EI, GJ] (N mm^2).
    depth_mm : float
        The inserted length L (mm), from the insertion point to the tip.
    tissue : Tissue, optional
        Model A's loads per layer (the foundation's k is the instantaneous, small-strain modulus); None: no tissue.
    insertion : Insertion, optional
        theta0, bevel angle phi, per-layer load scale.
    foundation : ViscoelasticFoundation
        d0, r and ell.
    rotations : needleshape.tissue.Rotations, optional
        Needle rotations during the insertion (as model A's): they turn the tissue's load and the base frame.
    channel_curvature_per_mm : float, optional
        The bevel's curvature kappa (1/mm, >= 0) of the path-following channel; None: the guide's axis.
    channel_length_mm : float, optional
        Length of the channel's arc (default: the depth; a rotation's depth in the S-shapes).
    ds_mm, tol : float
        Output grid spacing (mm) and collocation tolerance (:func:`~needleshape.simulate.kirchhoff_rod.solve_rod`).

    Returns
    -------
    ViscoelasticRodSimulation

    Raises
    ------
    NeedleShapeError
        On bad input (a missing or wrong foundation, a negative or non-finite channel curvature or length, those of
        :func:`~needleshape.simulate.kirchhoff_rod.solve_rod`) or if the rod does not converge.
    """
    if not isinstance(foundation, ViscoelasticFoundation):
        raise NeedleShapeError(f"simulation: truth model G needs a ViscoelasticFoundation, got "
                               f"{type(foundation).__name__}")
    b = _check_stiffness(stiffness)
    ins = insertion or Insertion()
    rest, tip_m = _bevel_channel(b, ins, channel_curvature_per_mm, channel_length_mm, depth_mm)
    sim = solve_rod(b, depth_mm, tissue, ins, tip_moment_body_nmm=tip_m, rotations=rotations, rest_path=rest,
                    foundation=foundation, ds_mm=ds_mm, tol=tol)
    # the displacement the foundation saw, as solve_rod measures it (laterally to the guide's axis or the channel)
    if rest is None:
        t0 = rot_x(ins.theta0_rad)[:, 2]  # Rot_z(alpha) keeps the axis
        v = sim.positions_mm - np.outer(sim.positions_mm @ t0, t0)
    else:
        pts, tan = rest.at(sim.s_mm)
        v = sim.positions_mm - pts.T
        v -= tan.T * np.einsum("ki,ki->k", tan.T, v)[:, None]
    disp = np.linalg.norm(v, axis=1)
    return ViscoelasticRodSimulation(**sim.fields(), foundation=foundation, displacement_mm=disp,
                                     modulus_factor=foundation.factor(sim.s_mm, disp, sim.depth_mm))
