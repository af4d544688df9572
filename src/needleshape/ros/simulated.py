"""A simulated lab bag: a scripted insertion recorded on the lab's topics (tests, benchmarks, demos).

The needle first rests straight outside the tissue (stage at 0 mm, unstrained wavelengths plus
noise) for ``still_s`` seconds, then follows a :class:`~needleshape.interrogators.scenario.Scenario`
(stage depth on ``pose.position.y``, the interrogator's peaks with drift, noise and lost peaks
omitted as the instrument does). Ground truth is the simulated rod itself (positions and frames,
mm), published with the stamp of the moment it shows, as a camera pipeline stamps its images.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..interrogators.scenario import Scenario, ScenarioSource
from . import messages as rm
from .bag import BagWriter
from .topics import FLOAT64_MULTI_ARRAY, POSE_ARRAY, POSE_STAMPED, Topics

#: Log time of the first message, ns (a plausible ROS time).
T0_NS = 1_700_000_000_000_000_000


def write_simulated_bag(path: str | os.PathLike, needle, scenario: Scenario, *, duration_s: float,
                        rate_hz: float = 1000.0, stage_rate_hz: float = 100.0, still_s: float = 0.5,
                        truth_times_s: Sequence[float] = (), storage: str = "sqlite3", processed: bool = True,
                        topics: Topics | None = None, reference_nm: np.ndarray | None = None,
                        still_noise_nm: float = 0.0005) -> Path:
    """Write a bag of a simulated insertion.

    Parameters
    ----------
    path : path
        New bag folder.
    needle : Needle
    scenario : Scenario
        What happens after the still phase (its time 0 is ``still_s``).
    duration_s : float
        Length of the bag after the still phase, s.
    rate_hz, stage_rate_hz : float
        Interrogator and stage rates.
    still_s : float
        Needle straight and outside the tissue (stage at 0 mm) at the start, s.
    truth_times_s : sequence of float
        Bag times (from the start, s) of ground-truth PoseArrays; each is logged 30 ms after the
        moment it shows, with that moment as its header stamp.
    storage : {"sqlite3", "mcap"}
    processed : bool
        Also write the processed topic (shifts against the reference).
    topics : Topics, optional
    reference_nm : ndarray, optional
        Unstrained wavelengths (default: the scenario source's).

    Returns
    -------
    Path of the bag.
    """
    t = topics or Topics()
    source = ScenarioSource(needle, scenario, reference_nm=reference_nm)
    ref = source.reference_nm
    rng = np.random.default_rng(scenario.seed + 1)
    n_still = int(round(still_s * rate_hz))
    n = n_still + int(round(duration_s * rate_hz))
    ts = rm.typestore()
    ser = ts.serialize_cdr
    events: list[tuple[int, str, bytes]] = []
    for i in range(n):
        tt = i / rate_hz
        if i < n_still:
            chans = list(ref + rng.normal(0.0, still_noise_nm, ref.shape))
        else:
            chans = source.peaks(tt - still_s)
        ns = T0_NS + int(round(tt * 1e9))
        events.append((ns, t.raw, ser(rm.wavelengths_message(chans), FLOAT64_MULTI_ARRAY)))
        if processed:
            shifts = [c - ref[k] for k, c in enumerate(chans) if c.size == ref.shape[1]]
            if len(shifts) == len(chans):  # the lab's node leaves out a channel it cannot subtract
                events.append((ns, t.processed, ser(rm.wavelengths_message(shifts), FLOAT64_MULTI_ARRAY)))
    pose_t = ts.types["geometry_msgs/msg/PoseStamped"]
    pose, point, quat = (ts.types[k] for k in ("geometry_msgs/msg/Pose", "geometry_msgs/msg/Point",
                                                "geometry_msgs/msg/Quaternion"))
    total_s = n / rate_hz
    for k in range(int(total_s * stage_rate_hz) + 1):
        tt = k / stage_rate_hz
        depth = 0.0 if tt < still_s else source.depth_mm(tt - still_s)
        ns = T0_NS + int(round(tt * 1e9))
        msg = pose_t(header=rm.header(ns, "stage"),
                     pose=pose(position=point(x=0.0, y=float(depth), z=0.0), orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0)))
        events.append((ns, t.stage, ser(msg, POSE_STAMPED)))
    for tt in truth_times_s:
        depth = source.depth_mm(tt - still_s)
        _, sol = source.solve(depth)
        ns = T0_NS + int(round(tt * 1e9))
        msg = rm.pose_array(sol.positions_mm, sol.frames, ns, "needle")
        events.append((ns + 30_000_000, t.gt_shape, ser(msg, POSE_ARRAY)))
    events.sort(key=lambda e: e[0])
    with BagWriter(path, storage) as w:
        w.add_topic(t.raw, FLOAT64_MULTI_ARRAY)
        if processed:
            w.add_topic(t.processed, FLOAT64_MULTI_ARRAY)
        w.add_topic(t.stage, POSE_STAMPED)
        if truth_times_s:
            w.add_topic(t.gt_shape, POSE_ARRAY)
        for ns, topic, raw in events:
            w.write_raw(topic, ns, raw)
    return Path(path)
