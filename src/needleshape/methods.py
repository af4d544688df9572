"""The shape methods, by name: one place that says which exist and which is the default.

Every method maps the curvatures of one sample to a :class:`~needleshape.estimate.ShapeResult`:

``METHODS[name](needle, curvatures, depth_mm, **options) -> ShapeResult``

and has a streaming counterpart, :func:`estimator`, for a sequence of samples (``sense --each``,
``live``, ``replay``, ``bench``): ``estimator(name, needle, **options)`` returns an object with
``update(curvatures, depth_mm) -> ShapeResult`` and ``reset()``. Options a method does not take
are refused (:class:`~needleshape.errors.EstimationError` naming them), never passed on silently.

Methods
-------
``"bayesian"`` (the default)
    A Bayesian model of the curvature profile (:mod:`needleshape.bayesian`): a mixture of regimes,
    each a physical picture of the shaft (loaded and clamped as in eq. 2, on one arc, on the path
    its bevel cut across rotations, held with a free tip, layered, or a flexible profile), weighed
    by their evidence and conditioned on the grating-averaged readings with interrogator noise and
    calibration error; closed form. The only method with an error bar that counts calibration and
    model-form error (``tip_radius95_mm``). It is the default because it has the lowest mean tip
    error of the four methods averaged over the insertion families of docs/accuracy.md on each of
    its truth models (not in every family), and its error bar holds on the truths with a rigid hold
    at the insertion point (a guide that gives: ``entry_stiffness_nmm_per_rad``).
``"lie-group"``
    The paper's model (:func:`needleshape.estimate.estimate_shape`): eq. (6) with the intrinsic
    curvature of eq. (2), fitted by Levenberg-Marquardt; the stream warm-starts each fit
    (:class:`needleshape.estimate.ShapeEstimator`).
``"interpolation"``, ``"constant-curvature"``
    The baselines of :mod:`needleshape.baselines` (no fit; a stream just calls them).
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, MutableMapping
from typing import TYPE_CHECKING, Protocol

import numpy as np

from .errors import EstimationError

if TYPE_CHECKING:
    from . import estimate

__all__ = ["METHODS", "DEFAULT_METHOD", "TAKES_TISSUE", "ShapeStream", "estimator", "estimate_shape", "method_options"]


class _Methods(MutableMapping):
    """Name -> method function. A built-in method's module is imported on its first use (the CLI's
    --help needs only the names); a caller may register its own functions."""

    def __init__(self) -> None:
        self._entries: dict[str, Callable | tuple[str, str]] = {
            "bayesian": ("bayesian", "bayesian_shape"), "lie-group": ("estimate", "estimate_shape"),
            "interpolation": ("baselines", "interpolation_shape"),
            "constant-curvature": ("baselines", "constant_curvature_shape")}

    def __getitem__(self, name: str) -> Callable:
        entry = self._entries[name]
        if isinstance(entry, tuple):
            module, attr = entry
            entry = getattr(importlib.import_module(f"{__package__}.{module}"), attr)
        return entry

    def __setitem__(self, name: str, fn: Callable) -> None:
        if not callable(fn):
            raise TypeError(f"a method must be callable, got {type(fn).__name__}")
        self._entries[name] = fn

    def __delitem__(self, name: str) -> None:
        del self._entries[name]

    def __iter__(self):
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)


#: Name -> ``f(needle, curvatures, depth_mm, **options) -> ShapeResult``.
METHODS: MutableMapping[str, Callable] = _Methods()

#: The method every command and :func:`estimate_shape` use unless told otherwise.
DEFAULT_METHOD = "bayesian"


class ShapeStream(Protocol):
    """What :func:`estimator` returns."""

    def update(self, curvatures: np.ndarray, depth_mm: float) -> estimate.ShapeResult:
        """The shape of one sample: curvatures (n_aa, 2) in 1/mm at insertion depth ``depth_mm``."""
        ...

    def reset(self) -> None:
        """Forget what earlier samples left behind (warm starts), e.g. after a new reference."""
        ...


class _Stateless:
    """A stream of a method without state: each sample is one call."""

    def __init__(self, fn: Callable, needle, options: dict) -> None:
        self._fn = fn
        self.needle = needle
        self._options = options

    def update(self, curvatures, depth_mm: float) -> estimate.ShapeResult:
        return self._fn(self.needle, curvatures, depth_mm, **self._options)

    def reset(self) -> None:
        pass


def _check_method(method: str) -> Callable:
    try:
        return METHODS[method]
    except (KeyError, TypeError):
        raise EstimationError(f"unknown method {method!r} (one of {', '.join(METHODS)})") from None


def method_options(method: str) -> tuple[str, ...]:
    """The keyword options ``METHODS[method]`` takes."""
    fn = _check_method(method)
    return tuple(p.name for p in inspect.signature(fn).parameters.values() if p.kind is p.KEYWORD_ONLY)


def _check_options(method: str, options: dict, allowed) -> None:
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise EstimationError(f"the {method} method takes no option {', '.join(unknown)} "
                              f"(its options: {', '.join(sorted(allowed))})")


#: Methods that take a tissue (layers) and needle rotations.
TAKES_TISSUE = ("bayesian", "lie-group")

#: Options of :class:`~needleshape.estimate.ShapeEstimator` (the lie-group stream).
_LIE_GROUP_STREAM = ("ds_mm", "fit_ds_mm", "theta0_deg", "intrinsic_for_depth", "kappa_c", "weights", "cache_size")


def estimator(method: str, needle, **options) -> ShapeStream:
    """A streaming estimator of ``method`` for ``needle``.

    Parameters
    ----------
    method : str
        A key of :data:`METHODS`.
    needle : Needle
    **options
        The method's options: for ``"lie-group"`` those of
        :class:`~needleshape.estimate.ShapeEstimator` (``ds_mm``, ``fit_ds_mm``, ``theta0_deg``,
        ``intrinsic_for_depth``, ``kappa_c``, ``weights``, ``cache_size``); for ``"bayesian"``
        those of :class:`~needleshape.bayesian.BayesianEstimator`; for the baselines their
        function's keyword options (:func:`method_options`).

    Returns
    -------
    ShapeStream
        ``update(curvatures, depth_mm) -> ShapeResult`` and ``reset()``.

    Raises
    ------
    EstimationError
        Unknown method, or an option the method does not take.
    """
    fn = _check_method(method)
    if method == "lie-group":
        from . import estimate

        _check_options(method, options, _LIE_GROUP_STREAM)
        return estimate.ShapeEstimator(needle, **options)
    if method == "bayesian":
        from . import bayesian

        _check_options(method, options, (*method_options(method), "cache_size"))
        return bayesian.BayesianEstimator(needle, **options)
    _check_options(method, options, method_options(method))
    return _Stateless(fn, needle, options)


def estimate_shape(needle, curvatures, depth_mm: float, *, method: str = DEFAULT_METHOD,
                   **options) -> estimate.ShapeResult:
    """The shape of one sample by ``method`` (default :data:`DEFAULT_METHOD`).

    ``options`` are the method's keyword options (:func:`method_options`); others are refused.
    """
    fn = _check_method(method)
    _check_options(method, options, method_options(method))
    return fn(needle, curvatures, depth_mm, **options)
