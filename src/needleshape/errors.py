"""Exception types. Every message names the file (or argument) and the problem in one line."""

from __future__ import annotations


class NeedleShapeError(Exception):
    """Base class of every error needleshape raises on bad input."""


class NeedleFileError(NeedleShapeError):
    """A needle parameter file is missing, malformed or inconsistent."""


class RecordingError(NeedleShapeError):
    """An FBG recording (interrogator log or CSV) is missing, malformed or unusable."""


class CalibrationError(NeedleShapeError):
    """Calibration data cannot determine (or does not fit) a calibration matrix."""


class DepthError(NeedleShapeError):
    """An insertion depth is out of range, or leaves no active area inside the tissue."""


class EstimationError(NeedleShapeError):
    """The shape estimation cannot be posed (e.g. too few measurements) or failed."""


class InputFileError(NeedleShapeError):
    """Any other input file (tissue, ground truth, manifest, image, ...) is unusable."""


class OutputError(NeedleShapeError):
    """An output cannot be written safely: it is an input, a special file, given twice, or unwritable."""
