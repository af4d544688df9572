"""ROS 2: the lab's topics, its message layouts, rosbag2 bags (sqlite3 and MCAP).

needleshape reads and writes the topics of the lab whose needles it models (its public packages
``ros2_hyperion_interrogator`` and ``ros2_needle_shape_publisher``; ``docs/ros2.md`` cites what
was taken from them). Everything goes through `rosbags <https://pypi.org/project/rosbags/>`_
(the ``ros`` extra): its storage plugins, its CDR serializer and its standard message types; no
byte of a bag or a message is encoded here.

- :mod:`.topics`: topic names and their remapping.
- :mod:`.messages`: shape <-> ``geometry_msgs/msg/PoseArray``, wavelengths <-> the lab's
  ``std_msgs/msg/Float64MultiArray`` layout, time stamps.
- :mod:`.bag`: reading a bag (topics, pairing wavelengths with the stage depth by time) and
  writing one atomically.
- :mod:`.reprocess`: ``needleshape bag sense``, a shape per sample of a recorded bag.
- :mod:`.record`: ``needleshape live --record-bag``, the same topics written while running.
"""

from __future__ import annotations

from functools import lru_cache

from ..errors import NeedleShapeError


def require_rosbags() -> None:
    """Raise a one-line error when the ``ros`` extra is not installed."""
    try:
        import rosbags.rosbag2  # noqa: F401
    except ImportError:  # pragma: no cover - depends on the environment
        raise NeedleShapeError("ROS 2 bags need rosbags: pip install 'needleshape[ros]'") from None


@lru_cache(maxsize=1)
def typestore():
    """The standard ROS 2 Humble message types (std_msgs, geometry_msgs, ...), from rosbags."""
    require_rosbags()
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)
