"""Live shape sensing: interrogator stream in, needle shape out at the interrogator's rate.

- :mod:`.pipeline`: :class:`ShapePipeline` (reference capture, curvatures, warm-started shape per
  sample), :class:`LiveShape`, :class:`DepthReading`, the shape flags.
- :mod:`.depth`: depth sources (fixed, schedule file, JSON-lines stream over TCP/UDP).
- :mod:`.recording`: HDF5 recording of every raw sample and shape (writer, checked reader).
- :mod:`.replay`: :func:`~.replay.replay`, the pipeline again on a recording, streamed.
- :mod:`.server`: WebSocket publishing (``/shapes``), the browser view (``/``), ZeroMQ.
- :mod:`.session`: :class:`LiveSession`, the asyncio orchestration with reconnects and staleness.

websockets, h5py and pyzmq are imported only when publishing, recording or ZeroMQ are used
(``pip install needleshape[live]``).
"""

from .depth import FixedDepth, ScheduleDepth, StreamDepth
from .pipeline import FLAGS, DepthReading, LiveShape, ShapePipeline
from .session import LiveSession

__all__ = ["FLAGS", "DepthReading", "FixedDepth", "LiveSession", "LiveShape", "ScheduleDepth", "ShapePipeline",
           "StreamDepth"]
