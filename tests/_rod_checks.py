"""Invariants every solved rod of the simulator must keep, shared by the truth models' tests."""

import numpy as np


def assert_rod_invariants(sim, tangent_atol: float = 5e-5) -> None:
    """Frames in SO(3) (to 1e-12), chords equal to the arclength steps (inextensible, to 1e-6 relative) and the
    centreline's tangent the frames' third axis (central differences on the output grid, to ``tangent_atol``)."""
    r = sim.frames
    np.testing.assert_allclose(np.einsum("kji,kjl->kil", r, r), np.broadcast_to(np.eye(3), r.shape), rtol=0, atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0, atol=1e-12)
    chords = np.linalg.norm(np.diff(sim.positions_mm, axis=0), axis=1)
    np.testing.assert_allclose(chords, np.diff(sim.s_mm), rtol=1e-6)
    tangent = np.gradient(sim.positions_mm, sim.s_mm, axis=0, edge_order=2)
    np.testing.assert_allclose(tangent, r[:, :, 2], rtol=0, atol=tangent_atol)
