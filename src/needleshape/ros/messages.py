"""Message conversions, in the layouts the lab's nodes use (``docs/ros2.md`` cites them).

- Wavelengths (``sensor/raw``, ``sensor/processed``): one ``Float64MultiArray``, the peaks of
  CH1, then CH2, ...; ``layout.dim`` has one entry per channel, labelled ``CH1``, ``CH2``, ...,
  whose ``size`` is the channel's *byte* count and ``stride`` the item size (8), so that
  ``size / stride`` peaks belong to it. An interrogator omits a lost peak, so a channel can carry
  fewer peaks than the needle has AAs. Dimensions following the standard ROS convention
  (``size`` = element count) are read too.
- Shapes (``state/current_shape``): ``PoseArray``, one pose per integration step from the
  insertion point to the tip: position in mm, orientation the body frame R(s) as a unit
  quaternion (``docs/conventions.md``).
- Curvatures (``state/curvatures``): ``Float64MultiArray`` ``[w1(AA1..AAn), w2(AA1..AAn)]`` in
  1/m, dims ``x`` and ``y`` (byte sizes, as above), the lab's layout and unit.
- kappa_c and omega_init (``state/kappac``, ``state/winit``): plain data, 1/mm.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputFileError
from . import typestore

ITEMSIZE = 8  # float64


def _t(name: str):
    return typestore().types[name]


# ------------------------------------------------------------------------------------------- time
def stamp(ns: int):
    """``builtin_interfaces/msg/Time`` of a time in nanoseconds."""
    ns = int(ns)
    return _t("builtin_interfaces/msg/Time")(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def stamp_ns(t) -> int:
    """Nanoseconds of a ``builtin_interfaces/msg/Time``."""
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def header(ns: int, frame_id: str):
    return _t("std_msgs/msg/Header")(stamp=stamp(ns), frame_id=frame_id)


# ------------------------------------------------------------------------------------------- arrays
def _dim(label: str, count: int):
    return _t("std_msgs/msg/MultiArrayDimension")(label=label, size=int(count) * ITEMSIZE, stride=ITEMSIZE)


def float64_array(values, dims=()) -> object:
    """``std_msgs/msg/Float64MultiArray`` of ``values`` with the given dimensions."""
    layout = _t("std_msgs/msg/MultiArrayLayout")(dim=list(dims), data_offset=0)
    return _t("std_msgs/msg/Float64MultiArray")(layout=layout, data=np.ascontiguousarray(values, dtype=np.float64).reshape(-1))


def float64(value: float):
    return _t("std_msgs/msg/Float64")(data=float(value))


def wavelengths_message(channels) -> object:
    """The lab's wavelength message from one array of peaks (nm) per channel (CH1 first)."""
    chans = [np.asarray(c, dtype=np.float64).reshape(-1) for c in channels]
    data = np.concatenate(chans) if chans else np.zeros(0)
    return float64_array(data, [_dim(f"CH{i + 1}", c.size) for i, c in enumerate(chans)])


def channels_of(msg, where: str) -> list[np.ndarray] | None:
    """Peaks per channel of a wavelength message; None when it has no layout (a flat array).

    Raises
    ------
    InputFileError
        When the dimensions do not add up to the data (``where`` names the bag and topic).
    """
    data = np.asarray(msg.data, dtype=np.float64)[int(msg.layout.data_offset):]
    dims = list(msg.layout.dim)
    if not dims:
        return None
    sizes = [int(d.size) for d in dims]
    strides = [int(d.stride) for d in dims]
    # the lab's layout: size is a byte count and stride the item size, size / stride peaks each
    if all(st > 0 and sz % st == 0 for sz, st in zip(sizes, strides)):
        counts = [sz // st for sz, st in zip(sizes, strides)]
        if sum(counts) == data.size:
            return _split(data, counts)
    if sum(sizes) == data.size:  # the standard convention: size is the element count
        return _split(data, sizes)
    labels = ",".join(d.label or "?" for d in dims)
    raise InputFileError(f"{where}: layout dims ({labels}) do not add up to the {data.size} values of the message")


def _split(data: np.ndarray, counts) -> list[np.ndarray]:
    ends = np.cumsum(counts)
    return [data[e - c : e] for e, c in zip(ends, counts)]


def curvatures_message(curvatures_per_mm: np.ndarray) -> object:
    """The lab's curvature message: ``[w1 of AA1..AAn, w2 of AA1..AAn]`` in 1/m (NaN: AA lost)."""
    k = np.asarray(curvatures_per_mm, dtype=np.float64).reshape(-1, 2) * 1e3
    return float64_array(k.T.reshape(-1), [_dim("x", k.shape[0]), _dim("y", k.shape[0])])


def curvatures_of(msg) -> np.ndarray:
    """(n_aa, 2) curvatures in 1/mm of a :func:`curvatures_message`."""
    d = np.asarray(msg.data, dtype=np.float64)
    return d.reshape(2, -1).T * 1e-3


# ------------------------------------------------------------------------------------------- shapes
def pose_array(positions_mm: np.ndarray, frames: np.ndarray, ns: int, frame_id: str) -> object:
    """``geometry_msgs/msg/PoseArray``: positions in mm, orientations R(s) as unit quaternions.

    Parameters
    ----------
    positions_mm : ndarray, shape (N, 3)
    frames : ndarray, shape (N, 3, 3)
        Rotation matrices (body frame in the insertion frame).
    ns : int
        Header stamp, nanoseconds.
    frame_id : str
    """
    p = np.asarray(positions_mm, dtype=np.float64).reshape(-1, 3)
    q = Rotation.from_matrix(np.asarray(frames, dtype=np.float64).reshape(-1, 3, 3)).as_quat()  # x, y, z, w
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise InputFileError("a shape with non-finite positions or frames is never published")
    pose, point, quat = _t("geometry_msgs/msg/Pose"), _t("geometry_msgs/msg/Point"), _t("geometry_msgs/msg/Quaternion")
    # positional arguments in the fields' order (Point x, y, z; Quaternion x, y, z, w): a third faster
    poses = [pose(point(a, b, c), quat(qx, qy, qz, qw)) for (a, b, c), (qx, qy, qz, qw) in zip(p.tolist(), q.tolist())]
    return _t("geometry_msgs/msg/PoseArray")(header=header(ns, frame_id), poses=poses)


def shape_message(result, ns: int, frame_id: str) -> object:
    """The PoseArray of a :class:`~needleshape.estimate.ShapeResult`."""
    return pose_array(result.positions_mm, result.frames, ns, frame_id)


def positions_of(msg) -> np.ndarray:
    """(N, 3) positions of a PoseArray, in the message's unit (mm on the lab's topics)."""
    return np.array([[p.position.x, p.position.y, p.position.z] for p in msg.poses], dtype=np.float64).reshape(-1, 3)


def frames_of(msg) -> np.ndarray:
    """(N, 3, 3) rotation matrices of a PoseArray's orientations."""
    q = np.array([[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w] for p in msg.poses],
                 dtype=np.float64).reshape(-1, 4)
    return Rotation.from_quat(q).as_matrix()
