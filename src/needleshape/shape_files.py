"""Shape files by extension: CSV, NumPy ``.npz``, MATLAB ``.mat`` (scipy.io) and HDF5 ``.h5`` (h5py).

Every format holds the same table and names (docs/conventions.md, "Output files"):

======================  ==========  =========================================================
name                    shape       meaning
======================  ==========  =========================================================
``sample``              (M,)        sample number of the row, from 0 (all 0 for one shape)
``s_mm``                (M,)        arclength from the insertion point (mm)
``xyz_mm``              (M, 3)      position x, y, z in the insertion frame (mm)
``curvature_per_mm``    (M, 3)      omega_1, omega_2 (bending), omega_3 (torsion) (1/mm)
``tip_mm``              (n, 3)      tip position of each shape (mm)
``depth_mm``            (n,)        insertion depth of each shape (mm)
``theta0_deg``          (n,)        initial rotation angle of each shape (deg)
``converged``           (n,)        1 if the fit converged (baselines: 1, no fit)
``method``              text        shape method
======================  ==========  =========================================================

M is the number of points of all shapes together, n the number of shapes. CSV keeps the plain
table ``[sample,]s_mm,x_mm,y_mm,z_mm`` that every other command reads. In ``.mat`` the vectors are
columns (``oned_as="column"``): ``load shape.mat; plot3(xyz_mm(:,1), xyz_mm(:,2), xyz_mm(:,3))``.
HDF5 stores each name as a dataset with a ``unit`` attribute (needs h5py: ``needleshape[live]``).
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ._io import atomic_write_bytes, atomic_write_text
from .errors import OutputError

__all__ = ["FORMATS", "shape_format", "shape_arrays", "write_shapes", "UNITS"]

#: Extension -> format name.
FORMATS = {".csv": "csv", ".npz": "npz", ".mat": "mat", ".h5": "hdf5", ".hdf5": "hdf5"}

UNITS = {"sample": "", "s_mm": "mm", "xyz_mm": "mm", "curvature_per_mm": "1/mm", "tip_mm": "mm",
         "depth_mm": "mm", "theta0_deg": "deg", "converged": "", "method": ""}


def shape_format(path: str | os.PathLike) -> str:
    """The format a shape file's extension asks for; OutputError for an unknown one."""
    ext = Path(path).suffix.lower()
    if ext not in FORMATS:
        raise OutputError(f"{path}: unknown shape file extension {ext or '(none)'!r}; "
                          f"use one of {', '.join(FORMATS)}")
    fmt = FORMATS[ext]
    if fmt == "hdf5":
        try:
            import h5py  # noqa: F401
        except ImportError:
            raise OutputError(f"{path}: writing HDF5 needs h5py (pip install needleshape[live]); "
                              "or use .csv, .npz or .mat") from None
    return fmt


def shape_arrays(results: Sequence, samples: Sequence[int] | None = None) -> dict:
    """The arrays of the table above for ``results`` (ShapeResult), numbered by ``samples``."""
    samples = list(range(len(results))) if samples is None else list(samples)
    counts = [r.s_mm.size for r in results]
    return {
        "sample": np.repeat(np.asarray(samples, dtype=np.int64), counts),
        "s_mm": np.concatenate([r.s_mm for r in results]),
        "xyz_mm": np.concatenate([r.positions_mm for r in results]),
        "curvature_per_mm": np.concatenate([r.curvature for r in results]),
        "tip_mm": np.array([r.positions_mm[-1] for r in results]).reshape(-1, 3),
        "depth_mm": np.array([r.depth_mm for r in results], dtype=float),
        "theta0_deg": np.array([math.degrees(r.theta0_rad) for r in results], dtype=float),
        "converged": np.array([bool(r.converged) for r in results], dtype=np.uint8),
        "method": str(results[0].method) if results else "",
    }


def _csv(arrays: dict, with_sample: bool) -> str:
    buf = io.StringIO()
    buf.write(("sample," if with_sample else "") + "s_mm,x_mm,y_mm,z_mm\n")
    for k, s, (x, y, z) in zip(arrays["sample"], arrays["s_mm"], arrays["xyz_mm"]):
        buf.write((f"{k}," if with_sample else "") + f"{s:.6f},{x:.6f},{y:.6f},{z:.6f}\n")
    return buf.getvalue()


def shape_csv(results: Sequence, samples: Sequence[int] | None = None, *, with_sample: bool = False) -> str:
    """The CSV text ``[sample,]s_mm,x_mm,y_mm,z_mm``."""
    return _csv(shape_arrays(results, samples), with_sample)


def write_shapes(path: str | os.PathLike, results: Sequence, samples: Sequence[int] | None = None, *,
                 with_sample: bool = False) -> Path:
    """Write shapes in the format of ``path``'s extension, atomically (see the module docstring).

    ``with_sample`` adds the ``sample`` column to CSV (the binary formats always have it).
    """
    path = Path(path)
    fmt = shape_format(path)
    arrays = shape_arrays(results, samples)
    if fmt == "csv":
        return atomic_write_text(path, _csv(arrays, with_sample))
    buf = io.BytesIO()
    if fmt == "npz":
        np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    elif fmt == "mat":
        from scipy.io import savemat

        savemat(buf, arrays, oned_as="column", do_compression=True)
    else:
        import h5py

        with h5py.File(buf, "w") as f:
            for name, value in arrays.items():
                if name == "method":
                    f.attrs["method"] = value
                    continue
                ds = f.create_dataset(name, data=value)
                ds.attrs["unit"] = UNITS[name]
            f.attrs["format"] = "needleshape-shapes"
            f.attrs["numbering"] = "sample from 0"
    return atomic_write_bytes(path, buf.getvalue())
