"""``needleshape live --record-bag``: the live session's samples and shapes as a ROS 2 bag.

:class:`LiveBagRecorder` is called by the live session for every published shape
(:meth:`LiveBagRecorder.add_shape`, cheap: it queues the shape) and writes, in a worker thread,
on the lab's topics (``docs/ros2.md``):

- the sample's peaks on the raw topic (a lost peak omitted, as the instrument does) and the depth
  used as a stage pose (``pose.position.y``, mm), for every shape;
- the shape (PoseArray), curvatures, kappa_c and omega_init at most ``shape_rate_hz`` times a
  second (default 20 Hz, the rate of the lab's shape node: a PoseArray costs ~1 ms of Python to
  build and serialize, too much for every sample at 1 kHz); ``tip_radius95`` with them when the
  method computed it.

Log times and header stamps are the host's wall clock when the frame was received, as
``ros2 bag record`` logs receive times. The bag is built under a temporary name and renamed into
place by :meth:`close`, so ``ros2 bag play OUT`` replays the session into a ROS 2 system. If the
writer falls behind by more than ``max_queue`` shapes, newer ones are dropped (counted in
``dropped``) rather than letting memory grow.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from pathlib import Path

import numpy as np

from . import messages as rm
from ..errors import NeedleShapeError
from .bag import BagWriter, check_output_bag
from .topics import FLOAT64, FLOAT64_MULTI_ARRAY, POSE_ARRAY, POSE_STAMPED, Topics


class LiveBagRecorder:
    """Write a live session's shapes to a new bag (see the module docstring).

    Parameters
    ----------
    path : path-like
        New bag folder (must not exist).
    storage : {"mcap", "sqlite3"}
    topics : Topics, optional
    shape_rate_hz : float
        Most shapes per second written as PoseArrays (inf: all).
    frame_id : str
    max_queue : int
        Shapes waiting for the writer beyond which new ones are dropped.
    inputs : paths the bag must not overwrite (needle, reference, ...).
    """

    def __init__(self, path, *, storage: str = "mcap", topics: Topics | None = None, shape_rate_hz: float = 20.0,
                 frame_id: str = "needle", max_queue: int = 20_000, inputs=()) -> None:
        if not shape_rate_hz > 0:
            raise ValueError(f"shape_rate_hz must be > 0, got {shape_rate_hz}")
        self.topics = topics or Topics()
        self._inputs = [p for p in inputs if p is not None]
        self.path = check_output_bag(path, self._inputs)  # here, so that a bad path fails before the session starts
        self.storage = storage
        self.frame_id = frame_id
        self._period_ns = 0 if math.isinf(shape_rate_hz) else int(1e9 / shape_rate_hz)
        self._next_shape_ns = 0
        self._offset_s = time.time() - time.perf_counter()  # perf_counter -> wall clock
        self._queue: collections.deque = collections.deque()
        self._max_queue = int(max_queue)
        self._wake = threading.Event()
        self._ready = threading.Event()
        self._stop = False
        self.samples = self.shapes = self.dropped = 0
        self.error: BaseException | None = None
        self.writer: BagWriter | None = None
        # the writer lives in its thread from start to end (sqlite3 connections belong to one thread)
        self._thread = threading.Thread(target=self._run, name="needleshape-bag-recorder", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self.writer is None:
            self._thread.join()
            raise NeedleShapeError(f"{self.path}: cannot create the bag ({self.error})")

    # -- called by the live session (event loop): cheap ---------------------------------------------
    def add_shape(self, shape) -> None:
        """Queue one published :class:`~needleshape.live.pipeline.LiveShape`."""
        if len(self._queue) >= self._max_queue:
            self.dropped += 1
            return
        receipt = shape.receipt_s if math.isfinite(shape.receipt_s) else time.perf_counter()
        self._queue.append((int((receipt + self._offset_s) * 1e9), shape))
        self._wake.set()

    __call__ = add_shape  # usable as the session's on_shape callback

    # -- worker thread ------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self.writer = BagWriter(self.path, self.storage, inputs=self._inputs, what="needleshape live --record-bag")
            t = self.topics
            for topic, kind in ((t.raw, FLOAT64_MULTI_ARRAY), (t.stage, POSE_STAMPED), (t.shape, POSE_ARRAY),
                                (t.curvatures, FLOAT64_MULTI_ARRAY), (t.kappac, FLOAT64_MULTI_ARRAY),
                                (t.winit, FLOAT64_MULTI_ARRAY)):
                self.writer.add_topic(topic, kind)
        except BaseException as exc:
            if self.writer is not None:
                self.writer.abort()
            self.writer, self.error = None, exc
            self._ready.set()
            return
        self._ready.set()
        while True:
            self._wake.wait(0.1)
            self._wake.clear()
            while self._queue:
                ns, shape = self._queue.popleft()
                if self.error is not None:
                    self.dropped += 1
                    continue
                try:
                    self._write(ns, shape)
                except BaseException as exc:  # keep the first failure for close(); the session goes on
                    self.error = exc
            if self._stop and not self._queue:
                break
        try:
            self.writer.close()  # what was written stays: it is the session's record
        except BaseException as exc:
            self.writer.abort()
            self.error = self.error or exc
            self._closed_ok = False
        else:
            self._closed_ok = True

    def _write(self, ns: int, shape) -> None:
        t, w = self.topics, self.writer
        grid = np.asarray(shape.wavelengths_nm, dtype=float)
        w.write(t.raw, ns, rm.wavelengths_message([row[np.isfinite(row)] for row in grid]))
        pose = rm.typestore().types
        msg = pose["geometry_msgs/msg/PoseStamped"](
            header=rm.header(ns, "stage"),
            pose=pose["geometry_msgs/msg/Pose"](
                position=pose["geometry_msgs/msg/Point"](x=0.0, y=float(shape.depth_mm), z=0.0),
                orientation=pose["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
        w.write(t.stage, ns, msg)
        self.samples += 1
        res = shape.result
        if res is None or "estimation_failed" in shape.flags or "not_converged" in shape.flags:
            return  # a failed or unconverged fit is never published as a shape
        if ns < self._next_shape_ns:
            return
        self._next_shape_ns = ns + self._period_ns
        w.write(t.shape, ns, rm.shape_message(res, ns, self.frame_id))
        w.write(t.curvatures, ns, rm.curvatures_message(shape.curvatures))
        w.write(t.kappac, ns, rm.float64_array(np.atleast_1d(res.kappa_c)))
        w.write(t.winit, ns, rm.float64_array(res.w_init))
        r95 = float(res.tip_radius95_mm)
        if math.isfinite(r95):
            w.add_topic(t.tip_radius95, FLOAT64)
            w.write(t.tip_radius95, ns, rm.float64(r95))
        self.shapes += 1

    # -- end ----------------------------------------------------------------------------------------
    def close(self) -> Path:
        """Write what is queued, finish the bag and move it to its name.

        Raises
        ------
        NeedleShapeError
            When the bag could not be finished (nothing is left under its name then). A failure
            while writing stops the recording but keeps what was written; see ``error``.
        """
        self._stop = True
        self._wake.set()
        self._thread.join()
        if not getattr(self, "_closed_ok", False):
            raise NeedleShapeError(f"{self.path}: the bag could not be finished ({self.error}); no bag was written")
        return self.path
