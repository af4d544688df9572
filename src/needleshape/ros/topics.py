"""The lab's topic names and types, and their remapping (labs rename namespaces).

Names and types follow the lab's nodes (``docs/ros2.md`` gives the sources). A remapping
``FROM:=TO`` works as in ``ros2 run ... --ros-args -r FROM:=TO``: it renames a topic that is
``FROM`` exactly, or that lies in the namespace ``FROM`` (``/needle:=/needle2`` moves every
``/needle/...`` topic).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, fields, replace

from ..errors import NeedleShapeError

FLOAT64_MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"
FLOAT64 = "std_msgs/msg/Float64"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"


@dataclass(frozen=True)
class Topics:
    """Topic names, inputs first.

    Attributes
    ----------
    raw : peak wavelengths, nm (hyperion talker ``sensor/raw``)
    processed : wavelength shifts against the interrogator node's reference, nm (``sensor/processed``)
    stage : insertion stage pose (``/stage/state/needle_pose``)
    gt_shape : camera ground truth
    shape, curvatures, kappac, winit, tip_radius95 : what ``bag sense`` and ``live --record-bag`` write
    """

    raw: str = "/needle/sensor/raw"
    processed: str = "/needle/sensor/processed"
    stage: str = "/stage/state/needle_pose"
    gt_shape: str = "/needle/state/gt_shape"
    shape: str = "/needle/state/current_shape"
    curvatures: str = "/needle/state/curvatures"
    kappac: str = "/needle/state/kappac"
    winit: str = "/needle/state/winit"
    tip_radius95: str = "/needle/state/tip_radius95"

    def remapped(self, rules: Iterable[str]) -> Topics:
        """Apply ``FROM:=TO`` rules in order (each to every name)."""
        out = self
        for rule in rules:
            src, sep, dst = rule.partition(":=")
            if not sep or not _valid(src) or not _valid(dst):
                raise NeedleShapeError(f"--remap {rule!r}: expected FROM:=TO with absolute topic names, e.g. /needle:=/needle2")
            src, dst = src.rstrip("/") or "/", dst.rstrip("/") or "/"
            changes = {}
            for f in fields(out):
                name = getattr(out, f.name)
                if name == src:
                    changes[f.name] = dst
                elif name.startswith(src + "/"):
                    changes[f.name] = dst + name[len(src):]
            out = replace(out, **changes)
        return out

    @property
    def outputs(self) -> dict[str, str]:
        """Output topic -> its message type."""
        return {self.shape: POSE_ARRAY, self.curvatures: FLOAT64_MULTI_ARRAY, self.kappac: FLOAT64_MULTI_ARRAY,
                self.winit: FLOAT64_MULTI_ARRAY, self.tip_radius95: FLOAT64}

    @property
    def inputs(self) -> dict[str, str]:
        """Input topic -> its expected message type."""
        return {self.raw: FLOAT64_MULTI_ARRAY, self.processed: FLOAT64_MULTI_ARRAY, self.stage: POSE_STAMPED,
                self.gt_shape: POSE_ARRAY}


def _valid(name: str) -> bool:
    """An absolute ROS name: ``/`` or ``/a/b_c`` (letters, digits, underscores between slashes)."""
    if name == "/":
        return True
    parts = name.strip("/").split("/")
    return name.startswith("/") and all(p and p.replace("_", "a").isalnum() and p.isascii() for p in parts)
