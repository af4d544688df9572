"""One interrogator sample as it comes off the wire, and its mapping onto (channel, AA) gratings.

Both instruments report, per sample, a variable number of peaks on each channel (a grating whose
reflection is too weak is simply missing) and a time stamp. :class:`PeakFrame` keeps exactly that;
:func:`assign_peaks` places the peaks of a channel onto the needle's active areas by nearest
expected wavelength, so a lost peak becomes NaN at the right AA instead of shifting the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class InterrogatorProtocolError(ConnectionError):
    """The instrument sent bytes that do not follow its protocol (a malformed frame).

    A ``ConnectionError`` (so an ``OSError``): it is a fault of the link, not of an input file.
    """


@dataclass(frozen=True)
class PeakFrame:
    """Peaks of one sample.

    Attributes
    ----------
    timestamp_s : float
        Instrument time stamp, s (seconds since the instrument's epoch, with its sub-second part).
    counts : ndarray of int, shape (n_channels,)
        Number of peaks reported on each channel (channel 1 first).
    wavelengths_nm : ndarray of float, shape (counts.sum(),)
        Peak wavelengths, nm, channel-major: all peaks of channel 1, then channel 2, ...
    serial : str
        Instrument serial number ('' when the frame does not carry it).
    receipt_s : float
        ``time.perf_counter()`` when the client finished reading the frame (for latency), s.
    """

    timestamp_s: float
    counts: np.ndarray
    wavelengths_nm: np.ndarray
    serial: str = ""
    receipt_s: float = float("nan")

    @property
    def n_channels(self) -> int:
        return int(self.counts.size)

    def channel(self, c: int) -> np.ndarray:
        """Peaks of channel ``c`` (1-based), nm."""
        if not 1 <= c <= self.counts.size:
            raise IndexError(f"channel {c} not in 1..{self.counts.size}")
        ends = np.cumsum(self.counts)
        return self.wavelengths_nm[ends[c - 1] - self.counts[c - 1] : ends[c - 1]]

    @classmethod
    def from_channels(cls, peaks: list[np.ndarray], timestamp_s: float, serial: str = "") -> PeakFrame:
        """Build a frame from one array of peaks (nm) per channel."""
        counts = np.array([len(p) for p in peaks], dtype=np.int64)
        flat = np.concatenate([np.asarray(p, dtype=np.float64) for p in peaks]) if peaks else np.zeros(0)
        return cls(float(timestamp_s), counts, flat, serial)


def assign_peaks(frame: PeakFrame, expected_nm: np.ndarray, window_nm: float = 2.5, *,
                 max_peaks: int | None = None) -> np.ndarray:
    """Place the peaks of a frame on the gratings of a needle.

    Parameters
    ----------
    frame : PeakFrame
        A sample with at least ``n_channels`` channels (extra channels are ignored).
    expected_nm : ndarray, shape (n_channels, n_aa)
        Where each grating's peak is expected (its reference wavelength), nm.
    window_nm : float
        A peak farther than this from every expected wavelength of its channel is ignored; it should
        be well below the spacing of the gratings on one fibre and above any strain/temperature shift.
    max_peaks : int, optional
        A channel reporting more peaks than this is not looked at (all NaN): the work per frame
        stays bounded whatever the instrument sends.

    Returns
    -------
    ndarray, shape (n_channels, n_aa)
        Wavelengths in nm, NaN where no peak was found (a lost peak). When two peaks fall on the
        same grating, the nearer one is kept.
    """
    expected_nm = np.asarray(expected_nm, dtype=float)
    n_ch, n_aa = expected_nm.shape
    out = np.full((n_ch, n_aa), np.nan)
    if frame.counts.size < n_ch:
        return out
    start = 0
    for c in range(n_ch):
        count = int(frame.counts[c])
        peaks = frame.wavelengths_nm[start : start + count]
        start += count
        if count == 0 or (max_peaks is not None and count > max_peaks):
            continue
        if count == n_aa and np.all(np.abs(peaks - expected_nm[c]) < window_nm):
            out[c] = peaks  # the usual case: every grating present, in order
            continue
        # every peak against every grating at once (count x n_aa, count bounded by max_peaks)
        d = np.abs(peaks[:, None] - expected_nm[c][None, :])
        d[~(d < window_nm)] = np.inf  # also NaN / inf peaks
        nearest = np.argmin(d, axis=1)  # each peak's grating
        dist = d[np.arange(count), nearest]
        for a in range(n_aa):
            mine = (nearest == a) & np.isfinite(dist)
            if mine.any():
                out[c, a] = peaks[mine][np.argmin(dist[mine])]
    return out


def frame_to_grid(frame: PeakFrame, n_channels: int, n_aa: int) -> np.ndarray:
    """Channel-major reshape when no expected wavelengths are known yet.

    Returns (n_channels, n_aa) wavelengths in nm; a channel whose count is not ``n_aa`` (a peak lost
    or an extra one) is all NaN, since without references it cannot be said which grating is missing.
    """
    out = np.full((n_channels, n_aa), np.nan)
    if frame.counts.size < n_channels:
        return out
    start = 0
    for c in range(n_channels):
        count = int(frame.counts[c])
        if count == n_aa:
            out[c] = frame.wavelengths_nm[start : start + count]
        start += count
    return out
