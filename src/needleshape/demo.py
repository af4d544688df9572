"""The paper's experiments, end to end, on simulated insertions (``needleshape demo``).

Kim et al. insert their needle (3 AAs at 70, 26 and 11 mm from the tip, calibration C1-C3) ten
times each into soft, hard and soft-hard phantoms at L = 90 mm, and into single layers at 60 and
120 mm, and compare the Lie-group model and the interpolation method with camera images. This
module runs the same design with :mod:`needleshape.simulate` standing in for the phantoms: a
Kirchhoff rod loaded by the tissue (no intrinsic curvature anywhere), read through the FBG forward
model into interrogator logs, with needle files calibrated by a simulated jig and a simulated
beam-theory experiment. Every trial goes through the same files and readers as real data:

    log -> fbg.read_recording -> fbg.average -> fbg.curvatures -> estimate_shape / baselines
        -> evaluate.compare with the image-like truth (z, y) and the exact 3D truth.

theta0 is not taken from the trial's own truth in the primary tables: as with a real set-up, where
the guide's misalignment is calibrated on separate trials, each trial gets the mean of the theta0
fitted to the images of the *other* trials of its scenario (leave-one-trial-out, per method and
calibration; :func:`leave_one_out_theta0`). The paper's protocol (Section IV: theta0 fitted to the
trial's own image, which peeks at the truth) is kept as a secondary table, labelled as such; the
simulation also knows the true theta0, so the demo reports the errors with it too. Soft-hard follows the paper's layered procedure through
:mod:`needleshape.tissue` when it is available. Numbers are computed on every run, never stored.
See ``docs/evaluation.md``.
"""

from __future__ import annotations

import csv
import io
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TextIO

import numpy as np
from scipy.optimize import minimize_scalar

from . import evaluate as ev
from . import fbg
from . import simulate as sm
from ._io import atomic_folder, atomic_write_bytes, atomic_write_text, check_outputs
from .errors import NeedleShapeError
from .needle import example_needle
from .rod import rot_x

__all__ = ["Scenario", "SCENARIOS", "CALIBRATIONS", "TrialResult", "DemoResult", "run_demo", "fit_theta0",
           "leave_one_out_theta0", "leave_one_out_theta0_sd"]


@dataclass(frozen=True)
class Scenario:
    """A tissue and an insertion depth (mm)."""

    tissue: str
    depth_mm: float

    @property
    def name(self) -> str:
        return f"{self.tissue}-{self.depth_mm:g}mm"

    @property
    def title(self) -> str:
        return f"{self.tissue}, L = {self.depth_mm:g} mm"


#: The paper's design: three tissues at 90 mm (Tables II-V), single layers at 60 and 120 mm (Fig. 10).
#: Soft-hard comes last: like the paper, it takes the layers' kappa_c and the depth law from the others.
SCENARIOS: tuple[Scenario, ...] = (
    Scenario("soft", 90.0), Scenario("hard", 90.0),
    Scenario("soft", 60.0), Scenario("soft", 120.0), Scenario("hard", 60.0), Scenario("hard", 120.0),
    Scenario("soft-hard", 90.0),
)
CALIBRATIONS = ("jig", "beam")
METHODS = ("model", "model, one layer", "interpolation", "constant curvature")


@dataclass(frozen=True, eq=False)
class TrialResult:
    """One method on one trial with one calibration.

    Attributes
    ----------
    scenario : Scenario
    trial : needleshape.simulate.Trial
    calibration : str
    method : str
        ``model``, ``interpolation``, ``constant curvature`` (and ``default (NAME)`` when the
        library's default method is none of these).
    shape : ShapeResult
        With theta0 fitted to this trial's image (the paper's protocol).
    measured : ndarray, shape (n_aa, 2)
        Curvatures read from the log with this calibration (1/mm).
    theta0_deg : float
        theta0 fitted to this trial's image truth (the paper's protocol; it peeks at the truth).
    errors : ShapeErrors
        Against the image-like truth (z, y), theta0 fitted to it (the paper's protocol; secondary).
    errors_3d : ShapeErrors
        Against the exact 3D truth, with the true theta0 (the FBG data alone).
    errors_true_theta0 : ShapeErrors
        Against the image-like truth with the simulation's true theta0.
    shape_true_theta0 : ShapeResult
        The shape with the true theta0.
    theta0_loo_deg : float
        theta0 from the other trials of the scenario: the mean of their ``theta0_deg`` for this method
        and calibration (leave-one-trial-out; no truth of this trial enters it).
    theta0_loo_sd_deg : float
        How far this trial's theta0 may be from ``theta0_loo_deg``, as the other trials' fits say
        (:func:`leave_one_out_theta0_sd`); the default method's error bar counts it.
    shape_loo : ShapeResult
        The shape with ``theta0_loo_deg`` (and, for the default method, its sd in the error bar).
    radius_loo_theta0_known_mm : float
        The default method's ``tip_radius95_mm`` of the same shape were ``theta0_loo_deg`` exact (NaN for the
        other methods): what the bar would claim without the sd.
    errors_loo : ShapeErrors
        Against the image-like truth, with ``theta0_loo_deg``: the primary tables.
    """

    scenario: Scenario
    trial: sm.Trial
    calibration: str
    method: str
    shape: object
    measured: np.ndarray
    theta0_deg: float
    errors: ev.ShapeErrors
    errors_3d: ev.ShapeErrors
    errors_true_theta0: ev.ShapeErrors
    shape_true_theta0: object = None
    theta0_loo_deg: float = math.nan
    shape_loo: object = None
    errors_loo: ev.ShapeErrors | None = None
    theta0_loo_sd_deg: float = math.nan
    radius_loo_theta0_known_mm: float = math.nan

    @property
    def label(self) -> str:
        return f"{self.method} ({self.calibration})"


@dataclass(frozen=True, eq=False)
class DemoResult:
    """What :func:`run_demo` produced.

    Attributes
    ----------
    out_dir : Path
    results : list of TrialResult
    tables : dict
        Table name -> markdown.
    files : list of Path
        Every file written.
    notes : list of str
        How the run was done (fallbacks, protocol).
    seconds : float
    """

    out_dir: Path
    results: list
    tables: dict
    files: list
    notes: list
    seconds: float
    kc_exponent: dict = field(default_factory=dict)

    def select(self, scenario: Scenario | None = None, calibration: str | None = None,
               method: str | None = None) -> list[TrialResult]:
        return [r for r in self.results if (scenario is None or r.scenario == scenario)
                and (calibration is None or r.calibration == calibration) and (method is None or r.method == method)]


# ------------------------------------------------------------------------------------------- helpers
class _Progress:
    """A plain progress bar on a text stream (redrawn in place on a terminal)."""

    def __init__(self, total: int, stream: TextIO | None, width: int = 30):
        self.total, self.stream, self.width, self.done = total, stream, width, 0
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()

    def step(self, what: str) -> None:
        self.done += 1
        if self.stream is None:
            return
        filled = int(self.width * self.done / self.total)
        line = (f"[{'#' * filled}{'.' * (self.width - filled)}] {self.done}/{self.total} trials "
                f"{time.perf_counter() - self.t0:5.1f} s  {what}")
        if self.tty:
            self.stream.write("\r" + line.ljust(90))
            if self.done == self.total:
                self.stream.write("\n")
        elif self.done == self.total or self.done % 10 == 0:
            self.stream.write(line + "\n")
        self.stream.flush()


def fit_theta0(positions_mm: np.ndarray, truth_yz: np.ndarray, *, bound_deg: float = 10.0) -> float:
    """theta0 (deg) that best fits a shape computed with theta0 = 0 to in-plane truth (eq. 10).

    R(0) = Rot_x(theta0) multiplies the whole solution of eqs. (6)-(8) from the left, so changing
    theta0 rotates the shape rigidly about the x axis through the insertion point.
    """
    truth = ev.Truth(truth_yz)

    def rmse(th_deg: float) -> float:
        p = positions_mm @ rot_x(math.radians(th_deg)).T
        return ev.compare(p, truth).rmse_mm

    res = minimize_scalar(rmse, bounds=(-bound_deg, bound_deg), method="bounded", options={"xatol": 1e-4})
    return float(res.x)


def leave_one_out_theta0(fitted_deg) -> np.ndarray:
    """theta0 of each trial from the others: out[i] = mean of ``fitted_deg[j]`` over j != i (deg).

    The fits are those of separate calibration trials of the same set-up (here: the other trials of
    the scenario, each fitted to its own image), so a trial's own truth never sets its theta0.

    Parameters
    ----------
    fitted_deg : array_like, shape (n,)
        theta0 fitted per trial (deg), n >= 2.

    Returns
    -------
    ndarray, shape (n,)
    """
    th = np.asarray(fitted_deg, dtype=float).reshape(-1)
    if th.size < 2 or not np.all(np.isfinite(th)):
        raise NeedleShapeError(f"leave-one-trial-out theta0 needs at least 2 finite fits, got {th.tolist()}")
    # from the other values themselves (not sum - own), so a trial's own fit cannot enter even by rounding
    return np.array([np.delete(th, i).mean() for i in range(th.size)])


def leave_one_out_theta0_sd(fitted_deg) -> np.ndarray:
    """How far each trial's theta0 may be from :func:`leave_one_out_theta0`'s (same input), from the other trials
    alone (deg, shape (n,)): :func:`needleshape.tissue.theta0_prediction_sd` of the others, what the default
    method's ``theta0_sd_deg`` wants; NaN when n < 3 (one other trial has no spread)."""
    from .tissue import theta0_prediction_sd

    th = np.asarray(fitted_deg, dtype=float).reshape(-1)
    leave_one_out_theta0(th)  # the same checks
    return np.array([theta0_prediction_sd(np.delete(th, i)) for i in range(th.size)])


def _theta0_and_shape(fn, kappa, truth: ev.Truth, rigid: bool):
    """theta0 fitted to the image truth (eq. 10), and the shape at it.

    For one layer theta0 only rotates the shape (``rigid``), so one shape and :func:`fit_theta0`
    suffice; with layers it also moves the boundaries s*, so needleshape.tissue.fit_theta0 solves
    the model at every trial angle.
    """
    api = _tissue_api()
    if not rigid and api is not None:
        fit = api.fit_theta0(lambda th: fn(kappa, th), truth)
        return fit.theta0_deg, fit.result
    th = fit_theta0(fn(kappa, 0.0).positions_mm, truth.points_mm)
    return th, fn(kappa, th)


def _tissue_api():
    """The layered-tissue module, if it has landed (kc scaling, eq. 3); else None."""
    try:
        from . import tissue  # noqa: F401
    except ImportError:
        return None
    return tissue


def _estimators(needle, scenario: Scenario, layered: dict | None, notes: list[str]):
    """Callables (curvatures, theta0_deg) -> ShapeResult for each method.

    ``layered`` (multi-layer tissue only) holds the layers' kappa_c and the depth-scaling exponent
    from the single-layer trials; without it, or without needleshape.tissue, the model fits one layer.
    """
    from . import baselines
    from .estimate import estimate_shape

    depth = scenario.depth_mm
    tissue = sm.tissue_preset(scenario.tissue)
    one_layer = lambda k, th: estimate_shape(needle, k, depth, theta0_deg=th)  # noqa: E731
    out = {"model": one_layer}
    if len(tissue.layers) > 1:
        model = _layered_model(needle, scenario, tissue, layered, notes)
        if model is not None:
            out = {"model": model, "model, one layer": one_layer}
    out["interpolation"] = lambda k, th: baselines.interpolation_shape(needle, k, depth, theta0_deg=th)
    out["constant curvature"] = lambda k, th: baselines.constant_curvature_shape(needle, k, depth, theta0_deg=th)
    name = _default_method()
    if name is not None:
        from .methods import METHODS as registry
        from .methods import method_options

        takes_sd = "theta0_sd_deg" in method_options(name)

        def default(k, th, sd=0.0):
            return registry[name](needle, k, depth, theta0_deg=th, **({"theta0_sd_deg": sd} if takes_sd else {}))

        default.takes_theta0_sd = takes_sd  # its error bar counts how well theta0 is known
        out[f"default ({name})"] = default
    return out


_CURRENT = {"lie-group", "interpolation", "constant-curvature"}


def _default_method() -> str | None:
    """The library's default method when it is none of the methods the demo already shows, else None."""
    try:
        from .methods import DEFAULT_METHOD
    except ImportError:
        return None
    return None if DEFAULT_METHOD in _CURRENT else DEFAULT_METHOD


def _layered_model(needle, scenario, tissue, layered, notes):
    """The paper's layered procedure via needleshape.tissue, or None (single-layer fallback)."""
    api = _tissue_api()
    if api is None or layered is None:
        why = "needleshape.tissue is not available" if api is None else "no single-layer trials at 90 mm ran first"
        msg = (f"{scenario.title}: {why}, so the model fits a single layer (kappa_c and omega_init) "
               "instead of eq. (3) with the layers' kappa_c")
        if msg not in notes:
            notes.append(msg)
        return None
    layers = []
    for i, sim_layer in enumerate(tissue.layers):
        fitted = layered["layers"][sim_layer.name]
        thick = sim_layer.thickness_mm if i < len(tissue.layers) - 1 else math.inf
        layers.append(replace(fitted, thickness_mm=thick))
    p = layered["exponent"]
    model_tissue = api.Tissue(tuple(layers), reference_depth_mm=90.0, scaling="power", scaling_power=p,
                              name=scenario.tissue)
    note = (f"{scenario.title}, {layered['calibration']}: model = eq. (3) with fixed kappa_c = " + ", ".join(
        f"{x.name} {x.kappa_c:.5f}" for x in layers) + " 1/mm (the single-layer means at "
        f"90 mm) scaled (L_i / 90 mm)^p with p = {p:.2f} {layered['exponent_source']}; omega_init fitted "
        "(needleshape.tissue). 'model, one layer' fits kappa_c and omega_init of eq. (2)")
    notes.append(note)

    def model(k, th):
        return api.estimate_in_tissue(needle, k, scenario.depth_mm, model_tissue, theta0_deg=th)

    model.layered = True
    return model


def _write_fig(path: Path, fig) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return atomic_write_bytes(path, buf.getvalue())


# ------------------------------------------------------------------------------------------- run
_STD = object()  # "the process's stream at call time" (sys.stdout/stderr may be replaced after import)


def run_demo(out_dir: str | Path = "needleshape-demo", *, n_trials: int = 10, seed: int = 0, figures: bool = True,
             progress: TextIO | None = _STD, scenarios: Sequence[Scenario] = SCENARIOS,
             stdout: TextIO | None = _STD) -> DemoResult:
    """Run the paper's experiment design on simulated data and write tables and figures.

    Parameters
    ----------
    out_dir : path
        Output folder (created; its parent must exist). It is built in a hidden sibling and
        swapped into place at the end, so it holds either the previous run or this one, never a
        mix (an interrupted run leaves the previous one). Only a new or empty folder, or one a
        previous run wrote, is replaced. Layout: ``tables/`` (markdown + CSV), ``figures/`` (PNG),
        ``data/`` (needle files, per-trial logs, truths and shapes), ``results.csv``, ``README.md``.
    n_trials : int
        Insertions per scenario (the paper: 10).
    seed : int
        Seed of everything random.
    figures : bool
        Write figures (needs matplotlib; without it the tables are still written).
    progress : text stream or None
        Where the progress bar goes (default ``sys.stderr``).
    scenarios : sequence of Scenario
        Default :data:`SCENARIOS`; soft-hard needs soft and hard at 90 mm first for its kappa_c
        (and their other depths for the depth law), else its model fits one layer.
    stdout : text stream or None
        Where the tables and the closing file list are printed (default ``sys.stdout``).

    Returns
    -------
    DemoResult
    """
    stdout = sys.stdout if stdout is _STD else stdout
    if n_trials < 2:
        raise NeedleShapeError(f"demo: need at least 2 trials per scenario, got {n_trials}")
    final = Path(out_dir)
    check_outputs([], [], records=[final])
    with atomic_folder(final, what="needleshape demo") as staging:
        result = _run(staging, n_trials=n_trials, seed=seed, figures=figures, progress=progress, scenarios=scenarios)
    result = replace(result, out_dir=final, files=[final / p.relative_to(staging) for p in result.files])
    if stdout is not None:
        _print_summary(result, stdout)
    return result


def _run(out: Path, *, n_trials: int, seed: int, figures: bool, progress, scenarios) -> DemoResult:
    """Everything of :func:`run_demo` but the folder swap and the summary, written into ``out``."""
    t_start = time.perf_counter()
    progress = sys.stderr if progress is _STD else progress
    for sub in ("tables", "figures", "data"):
        (out / sub).mkdir(exist_ok=True)
    files: list[Path] = []
    notes: list[str] = [
        "theta0 (primary tables): each trial takes the mean theta0 fitted to the images of the other trials of "
        "its scenario, per method and calibration (leave-one-trial-out: calibration trials separate from the "
        "trial, so no trial's own truth sets its theta0); the paper's protocol (theta0 fitted to the trial's own "
        "image, Section IV) is the secondary table, 'true theta0' tables use the simulation's value",
        "truth: image-like (z, y) at 1 mm with 0.05 mm noise (eq. 10 RMSE, tip error); exact 3D truth for the 3D table",
        "each method gets its own theta0 fits (the paper does not say how its interpolation baseline was placed)",
        "no rigid registration",
    ]
    base = example_needle()
    ref = sm.default_reference_wavelengths(base)
    physical = replace(base, reference_wavelengths_nm=ref)
    needles = {c: sm.miscalibrate(physical, np.random.default_rng([seed, 100 + i]), c)
               for i, c in enumerate(CALIBRATIONS)}
    files.append(physical.save(out / "data" / "needle_true.json"))
    for c, n in needles.items():
        files.append(n.save(out / "data" / f"needle_{c}.json"))

    bar = _Progress(n_trials * len(scenarios), progress)
    results: list[TrialResult] = []
    for si, sc in enumerate(scenarios):
        tissue = sm.tissue_preset(sc.tissue)
        rng = np.random.default_rng([seed, si])
        estimators = {c: _estimators(needles[c], sc, _layered_inputs(results, tissue, c) if len(tissue.layers) > 1
                                     else None, notes) for c in CALIBRATIONS}

        def on_trial(trial, sc=sc, estimators=estimators):
            folder = out / "data" / sc.name / f"trial_{trial.index:02d}"
            folder.mkdir(parents=True, exist_ok=True)
            sm.write_trial(folder, trial)
            # read back what was written: the demo uses the same path as real data
            rec = fbg.read_recording(folder / "fbg.txt", physical.n_channels, physical.n_aa)
            sample = rec.mean()
            truth_yz, truth_3d = ev.Truth(trial.truth_yz, "image"), ev.Truth(trial.truth_xyz, "3d")
            true_th = math.degrees(trial.insertion.theta0_rad)
            for c in CALIBRATIONS:
                k = fbg.curvatures(needles[c], sample, ref)
                for m, fn in estimators[c].items():
                    th, shape = _theta0_and_shape(fn, k, truth_yz, rigid=not getattr(fn, "layered", False))
                    known = fn(k, true_th)
                    label = f"{m} ({c})"
                    results.append(TrialResult(
                        sc, trial, c, m, shape, k, th,
                        ev.compare(shape.positions_mm, truth_yz, s_mm=shape.s_mm, method=label),
                        ev.compare(known.positions_mm, truth_3d, s_mm=known.s_mm, method=label),
                        ev.compare(known.positions_mm, truth_yz, s_mm=known.s_mm, method=label), known))
            bar.step(sc.title)

        sm.simulate_trials(physical, tissue, sc.depth_mm, n_trials, rng, reference_nm=ref, on_trial=on_trial)
        _leave_one_out(results, sc, estimators)
        for r in results:
            if r.scenario == sc and r.method in ("model", "interpolation"):
                folder = out / "data" / sc.name / f"trial_{r.trial.index:02d}"
                # the primary shape (theta0 from the other trials) and the paper's (fitted to this image)
                ev.write_shape(folder / f"shape_{r.method}_{r.calibration}.csv", r.shape_loo.s_mm,
                               r.shape_loo.positions_mm)
                ev.write_shape(folder / f"shape_{r.method}_{r.calibration}_theta0-fitted.csv", r.shape.s_mm,
                               r.shape.positions_mm)
        files.extend(sorted(p for p in (out / "data" / sc.name).rglob("*") if p.is_file()))

    tables, csvs, kc_exp = _tables(results, scenarios)
    for name, md in tables.items():
        files.append(atomic_write_text(out / "tables" / f"{name}.md", md))
    for name, text in csvs.items():
        files.append(atomic_write_text(out / "tables" / f"{name}.csv", text))
    files.append(atomic_write_text(out / "results.csv", _results_csv(results)))

    fig_note = None
    if figures:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            fig_note = "figures skipped: matplotlib is not installed (pip install needleshape[plot])"
        else:
            files.extend(_figures(results, out / "figures", scenarios))
    else:
        fig_note = "figures skipped (--no-figures)"
    if fig_note:
        notes.append(fig_note)

    seconds = time.perf_counter() - t_start
    body = "\n".join(tables.values())
    readme = ("# needleshape demo: the experiments of Kim et al. on simulated insertions\n\n"
              f"{n_trials} trials per scenario, seed {seed}, {seconds:.1f} s.\n\n## Notes\n\n"
              + "".join(f"- {n}\n" for n in notes) + "\n## Tables\n\n" + body
              + "\n## Files\n\n- `tables/`: the tables above, markdown and CSV\n- `figures/`: Figs. 7, 9, 10, 11, 12 "
                "analogs (PNG)\n- `data/`: needle files (true, jig, beam) and per trial `fbg.txt` (interrogator log), "
                "`truth_yz.csv`, `truth_xyz.csv`, `shape_true.csv`, `curvature_true.csv`, `shape_*.csv`\n"
                "- `results.csv`: every trial, calibration and method\n")
    files.append(atomic_write_text(out / "README.md", readme))
    files.append(atomic_write_text(out / "tables.md", body))
    return DemoResult(out, results, tables, files, notes, seconds, kc_exp)


def _print_summary(result: DemoResult, stdout: TextIO) -> None:
    """The tables, the notes and where the files are (after the folder is in place)."""
    out, tables, notes = result.out_dir, result.tables, result.notes
    fig_note = next((n for n in notes if n.startswith("figures skipped")), None)
    stdout.write("\n".join(tables.values()) + "\n")
    for n in notes:
        stdout.write(f"note: {n}\n")
    n_done = len({(r.scenario, r.trial.index) for r in result.results})
    stdout.write(f"\n{n_done} trials in {result.seconds:.1f} s. Files in {out}/:\n"
                 f"  {out}/README.md      tables and notes\n"
                 f"  {out}/tables/        {len(tables)} tables (.md and .csv)\n"
                 + (f"  {out}/figures/       {len(list((out / 'figures').glob('*.png')))} figures (PNG)\n"
                    if not fig_note else f"  ({fig_note})\n")
                 + f"  {out}/data/          needle files, logs, truths, shapes per trial\n"
                   f"  {out}/results.csv    every trial, calibration and method\n")
    stdout.flush()


def _leave_one_out(results: list[TrialResult], sc: Scenario, estimators: dict) -> None:
    """Fill theta0_loo_deg, shape_loo and errors_loo of the scenario's results (in place)."""
    for c in CALIBRATIONS:
        for m, fn in estimators[c].items():
            idx = [i for i, r in enumerate(results) if r.scenario == sc and r.calibration == c and r.method == m]
            fits = [results[i].theta0_deg for i in idx]
            for i, th, sd in zip(idx, leave_one_out_theta0(fits), leave_one_out_theta0_sd(fits)):
                r = results[i]
                told = getattr(fn, "takes_theta0_sd", False) and math.isfinite(sd)
                shape = fn(r.measured, float(th), float(sd)) if told else fn(r.measured, float(th))
                known = fn(r.measured, float(th)).tip_radius95_mm if told else math.nan
                errs = ev.compare(shape.positions_mm, ev.Truth(r.trial.truth_yz, "image"), s_mm=shape.s_mm,
                                  method=r.label)
                results[i] = replace(r, theta0_loo_deg=float(th), shape_loo=shape, errors_loo=errs,
                                     theta0_loo_sd_deg=float(sd), radius_loo_theta0_known_mm=float(known))


def _layered_inputs(results: list[TrialResult], tissue: sm.Tissue, calibration: str) -> dict | None:
    """Step one of the paper's layered procedure, from the single-layer trials already run.

    Each layer's kappa_c is the mean of the model's fits at 90 mm in that tissue (Table II); the
    depth-scaling exponent p is the mean log-log slope of kappa_c against L over the single-layer
    tissues run at several depths (the Fig. 10 check), clipped at 0; without such runs the paper's
    p = 1.
    """
    api = _tissue_api()
    if api is None:
        return None
    layers = {}
    for layer in tissue.layers:
        kc = [r.shape.kappa_c[0] for r in results if r.calibration == calibration and r.method == "model"
              and r.scenario == Scenario(layer.name, 90.0)]
        if not kc:
            return None
        layers[layer.name] = api.layer_from_trials(layer.name, kc, 90.0)
    slopes = []
    for layer in tissue.layers:
        by_depth = {}
        for r in results:
            if r.calibration == calibration and r.method == "model" and r.scenario.tissue == layer.name:
                by_depth.setdefault(r.scenario.depth_mm, []).append(r.shape.kappa_c[0])
        if len(by_depth) >= 2:
            d = np.array(sorted(by_depth))
            m = np.array([np.mean(by_depth[x]) for x in d])
            slopes.append(float(np.polyfit(np.log(d), np.log(m), 1)[0]))
    if slopes:
        return {"layers": layers, "exponent": max(0.0, float(np.mean(slopes))), "calibration": calibration,
                "exponent_source": "(measured here: the mean kappa_c-vs-L slope of the single layers)"}
    return {"layers": layers, "exponent": 1.0, "calibration": calibration,
            "exponent_source": "(the paper's kappa_c ~ L)"}


# ------------------------------------------------------------------------------------------- tables
def _label_order(label: str) -> tuple:
    method, cal = label.rsplit(" (", 1)
    # the library's default method, when the demo adds it, comes first
    rank = -1 if method.startswith("default (") else METHODS.index(method)
    return rank, CALIBRATIONS.index(cal.rstrip(")"))


def _error_table(results, sc: Scenario, attr: str, title: str, metrics=("tip_error_mm", "rmse_mm")):
    errs = sorted((getattr(r, attr) for r in results if r.scenario == sc), key=lambda e: _label_order(e.method))
    summ = ev.summarize(errs)
    return ev.summary_markdown(summ, metrics, title=title), ev.summary_csv(summ, extra={"scenario": sc.name})


def _fmt_kc(values) -> str:
    """kappa_c as the paper's Table II writes it: 0.0017 ± 3.16e-04."""
    s = ev.Stat.of(values)
    return "-" if s.n == 0 else f"{s.mean:.4f} ± {s.std:.2e}"


def _tables(results: list[TrialResult], scenarios: Sequence[Scenario]):
    tables: dict[str, str] = {}
    csvs: dict[str, str] = {}
    have = set(scenarios)

    def kc_of(sc, c):
        return [r.shape.kappa_c[0] for r in results if r.scenario == sc and r.calibration == c and r.method == "model"
                and r.shape.kappa_c.size]

    # Table II: kappa_c at 90 mm
    single = [t for t in ("soft", "hard") if Scenario(t, 90.0) in have]
    if single:
        lines = ["**Table II analog: kappa_c (mean ± std) [1/mm], L = 90 mm**", "",
                 "| calibration | " + " | ".join(f"{t} phantom" for t in single) + " |",
                 "| --- | " + " | ".join("---:" for _ in single) + " |"]
        rows = ["calibration," + ",".join(f"{t}_mean,{t}_std" for t in single)]
        for c in CALIBRATIONS:
            lines.append(f"| {c} | " + " | ".join(_fmt_kc(kc_of(Scenario(t, 90.0), c)) for t in single) + " |")
            stats = [ev.Stat.of(kc_of(Scenario(t, 90.0), c)) for t in single]
            rows.append(c + "," + ",".join(f"{s.mean:.6g},{s.std:.6g}" for s in stats))
        tables["table2_kappa_c"] = "\n".join(lines) + "\n"
        csvs["table2_kappa_c"] = "\n".join(rows) + "\n"

    # Tables III (soft, hard) and IV (soft-hard): theta0 from the other trials; the paper's protocol
    # (theta0 fitted to the trial's own image) after them, then true theta0, then 3D
    names = {"soft": "Table III analog", "hard": "Table III analog (hard)", "soft-hard": "Table IV analog"}
    for t in ("soft", "hard", "soft-hard"):
        sc = Scenario(t, 90.0)
        if sc not in have:
            continue
        md, text = _error_table(results, sc, "errors_loo", f"{names[t]}: {sc.title}, {_LOO_TITLE}")
        tables[f"errors_{sc.name}"] = md
        csvs[f"errors_{sc.name}"] = text
    others = [sc for sc in scenarios if sc.depth_mm != 90.0]
    if others:
        tables["errors_depths"], csvs["errors_depths"] = _combined(
            results, others, "errors_loo", f"Errors at other depths, {_LOO_TITLE}")
    tables["errors_paper_protocol"], csvs["errors_paper_protocol"] = _combined(
        results, scenarios, "errors",
        "Secondary, the paper's protocol: theta0 fitted to each trial's own image (Section IV; this peeks at "
        "the truth it is scored against)")
    tables["errors_fbg_only"], csvs["errors_fbg_only"] = _combined(
        results, scenarios, "errors_true_theta0",
        "FBG data alone: the simulation's true theta0, no truth used (in-plane, eq. 10)")
    tables["errors_3d"], csvs["errors_3d"] = _combined(
        results, [sc for sc in scenarios if sc.depth_mm == 90.0] or list(scenarios), "errors_3d",
        "Against the exact 3D truth, true theta0 (out-of-plane included)",
        metrics=("tip_distance_mm", "rmse_3d_mm", "max_error_mm"))
    bar = _error_bar_table(results, scenarios)
    if bar is not None:
        tables["error_bar"], csvs["error_bar"] = bar
    tables["verdict"] = _verdict(results, scenarios)

    # Table V: theta0
    tissues = [t for t in ("soft", "hard", "soft-hard") if Scenario(t, 90.0) in have]
    if tissues:
        def th(c, t, true=False):
            # the fitted theta0 of the model with calibration c; or the simulation's (once per trial)
            rs = [r for r in results if r.scenario == Scenario(t, 90.0) and r.method == "model"
                  and r.calibration == (CALIBRATIONS[0] if true else c)]
            return ev.Stat.of(math.degrees(r.trial.insertion.theta0_rad) if true else r.theta0_deg for r in rs)

        lines = ["**Table V analog: theta0 statistics, mean (standard deviation) [deg], model**", "",
                 "| | " + " | ".join(f"{t} [°]" for t in tissues) + " |", "| --- | " + " | ".join("---:" for _ in tissues) + " |"]
        rows = ["row," + ",".join(f"{t}_mean,{t}_std" for t in tissues)]
        for c, true in [(c, False) for c in CALIBRATIONS] + [("true (simulation)", True)]:
            stats = [th(c, t, true) for t in tissues]
            lines.append(f"| {c} | " + " | ".join(f"{s.mean:.4f}({s.std:.4f})" for s in stats) + " |")
            rows.append(c + "," + ",".join(f"{s.mean:.6g},{s.std:.6g}" for s in stats))
        tables["table5_theta0"] = "\n".join(lines) + "\n"
        csvs["table5_theta0"] = "\n".join(rows) + "\n"

    # kappa_c against L (Fig. 10's question): constant, ~L or ~L^2?
    kc_exp: dict = {}
    depth_t = [t for t in ("soft", "hard") if sum(1 for sc in scenarios if sc.tissue == t) >= 2]
    if depth_t:
        all_d = sorted({sc.depth_mm for sc in scenarios if sc.tissue in depth_t})
        lines = ["**kappa_c against L (Fig. 10 check), jig calibration**", "",
                 "| tissue | " + " | ".join(f"L = {d:g} mm" for d in all_d) + " | exponent p (kc ~ L^p) | closest hypothesis |",
                 "| --- | " + "---: | " * (len(all_d) + 1) + "--- |"]
        rows = ["tissue,depth_mm,kappa_c_mean,kappa_c_std,n"]
        for t in depth_t:
            ds = sorted(sc.depth_mm for sc in scenarios if sc.tissue == t)
            means = []
            cells = []
            for d in all_d:
                vals = kc_of(Scenario(t, d), "jig") if d in ds else []
                s = ev.Stat.of(vals)
                cells.append(_fmt_kc(vals))
                if vals:
                    means.append((d, s.mean))
                    rows.append(f"{t},{d:g},{s.mean:.6g},{s.std:.6g},{s.n}")
            dd, mm = np.array(means).T
            p = float(np.polyfit(np.log(dd), np.log(mm), 1)[0])
            kc_exp[t] = p
            hyp = min((0, "constant"), (1, "kc ~ L"), (2, "kc ~ L^2"), key=lambda h: abs(h[0] - p))[1]
            lines.append(f"| {t} | " + " | ".join(cells) + f" | {p:.2f} | {hyp} |")
        tables["kappa_c_vs_L"] = "\n".join(lines) + "\n"
        csvs["kappa_c_vs_L"] = "\n".join(rows) + "\n"
    return tables, csvs, kc_exp


_LOO_TITLE = "theta0 from the other trials (leave-one-trial-out mean of their image fits)"


def _combined(results, scenarios, attr: str, title: str, metrics=("tip_error_mm", "rmse_mm")):
    """One table over several scenarios: a row per (scenario, method)."""
    lines = [f"**{title}**", "", "| scenario | method | n | " + " | ".join(ev.METRICS[m] for m in metrics) + " |",
             "| --- | --- | ---: | " + " | ".join("---:" for _ in metrics) + " |"]
    text = []
    for sc in scenarios:
        errs = sorted((getattr(r, attr) for r in results if r.scenario == sc), key=lambda e: _label_order(e.method))
        summ = ev.summarize(errs)
        for su in summ:
            lines.append(f"| {sc.title} | {su.method} | {su.n_trials} | "
                         + " | ".join(su.stats[m].format() for m in metrics) + " |")
        csv_text = ev.summary_csv(summ, extra={"scenario": sc.name})
        text.append(csv_text if not text else csv_text.split("\n", 1)[1])
    return "\n".join(lines) + "\n", "".join(text)


def _mean_metric(results, sc, c, m, attr, metric):
    return ev.Stat.of(getattr(getattr(r, attr), metric) for r in results
                      if r.scenario == sc and r.calibration == c and r.method == m).mean


def _error_bar_table(results, scenarios) -> tuple[str, str] | None:
    """How often the default method's 95 % tip sphere holds the exact 3D tip: with theta0 from the other trials
    (and their spread in the bar: the primary protocol), and with the true theta0. None without a default of its own."""
    own = [r for r in results if r.method.startswith("default") and math.isfinite(getattr(r.shape, "tip_radius95_mm",
                                                                                             math.nan))]
    if not own:
        return None

    def tip_3d(shape, trial) -> float:  # as errors_3d's tip_distance_mm, which only the true theta0's shape has
        return float(np.linalg.norm(np.asarray(shape.positions_mm)[-1] - trial.truth_xyz[-1]))

    lines = [f"**Error bar of the default method ({own[0].method}): trials whose exact 3D tip lies inside "
             "tip_radius95_mm**", "",
             "| scenario | calibration | n | theta0 sd [deg] | theta0 from other trials: holds | median radius / "
             "median error | the same without the sd: holds | true theta0: holds | median radius / median error |",
             "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    rows = ["scenario,calibration,n,theta0_sd_deg,coverage_loo,radius_loo_mm,tip_3d_loo_mm,coverage_loo_without_sd,"
            "coverage_true_theta0,radius_true_theta0_mm,tip_3d_true_theta0_mm"]
    pooled = {"loo": [], "known": [], "true": []}

    def cells(pairs):
        e, r = np.array(pairs).T
        return float(np.mean(e <= r)), float(np.median(r)), float(np.median(e))

    for sc in scenarios:
        for c in CALIBRATIONS:
            rs = [r for r in own if r.scenario == sc and r.calibration == c]
            if not rs:
                continue
            loo = [(tip_3d(r.shape_loo, r.trial), r.shape_loo.tip_radius95_mm) for r in rs]
            known = [(e, r.radius_loo_theta0_known_mm) for (e, _), r in zip(loo, rs)]
            true = [(r.errors_3d.tip_distance_mm, r.shape_true_theta0.tip_radius95_mm) for r in rs]
            pooled["loo"] += loo
            pooled["known"] += known
            pooled["true"] += true
            (cl, rl, el), (ck, _, _), (ct, rt, et) = cells(loo), cells(known), cells(true)
            sd = float(np.median([r.theta0_loo_sd_deg for r in rs]))
            lines.append(f"| {sc.title} | {c} | {len(rs)} | {sd:.2f} | {cl:.0%} | {rl:.3f} / {el:.3f} mm | {ck:.0%} "
                         f"| {ct:.0%} | {rt:.3f} / {et:.3f} mm |")
            rows.append(f"{sc.name},{c},{len(rs)},{sd:.6g},{cl:.6g},{rl:.6g},{el:.6g},{ck:.6g},{ct:.6g},{rt:.6g},{et:.6g}")
    (cl, rl, el), (ck, _, _), (ct, rt, et) = cells(pooled["loo"]), cells(pooled["known"]), cells(pooled["true"])
    lines += [f"| **all** | | {len(pooled['loo'])} | | **{cl:.0%}** | {rl:.3f} / {el:.3f} mm | {ck:.0%} | **{ct:.0%}** "
              f"| {rt:.3f} / {et:.3f} mm |", "",
              "With theta0 from the other trials the bar counts their spread (theta0_sd_deg, "
              "leave_one_out_theta0_sd); each calibration is one draw shared by all its trials, so its trials miss "
              "or hold together."]
    return "\n".join(lines) + "\n", "\n".join(rows) + "\n"


def _verdict(results, scenarios) -> str:
    """Where the model's mean RMSE beats the interpolation's, per protocol (computed, not asserted)."""
    lines = ["**Model against interpolation: mean RMSE (eq. 10), lower is better**", "",
             "| scenario | calibration | theta0 from other trials: model / interpolation [mm] "
             "| theta0 fitted to own image (paper): model / interpolation [mm] "
             "| true theta0: model / interpolation [mm] |",
             "| --- | --- | ---: | ---: | ---: |"]
    attrs = ("errors_loo", "errors", "errors_true_theta0")
    wins = dict.fromkeys(attrs, 0)
    total = 0
    for sc in scenarios:
        for c in CALIBRATIONS:
            cells = []
            for attr in attrs:
                a = _mean_metric(results, sc, c, "model", attr, "rmse_mm")
                b = _mean_metric(results, sc, c, "interpolation", attr, "rmse_mm")
                wins[attr] += int(a < b)
                cells.append(f"{a:.4f} / {b:.4f}{' (model)' if a < b else ''}")
            total += 1
            lines.append(f"| {sc.title} | {c} | " + " | ".join(cells) + " |")
    lines += ["", f"The model has the lower mean RMSE in {wins['errors_loo']} of {total} cases with theta0 from the "
              f"other trials, {wins['errors']} of {total} with theta0 fitted to the trial's own image (the paper's "
              f"protocol) and {wins['errors_true_theta0']} of {total} with the true theta0."]
    return "\n".join(lines) + "\n"


def _results_csv(results: list[TrialResult]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    # *_loo: theta0 from the other trials (the primary tables); *_fit: theta0 fitted to this trial's image
    w.writerow(["scenario", "trial", "calibration", "method", "theta0_loo_deg", "theta0_fit_deg", "theta0_true_deg",
                "kappa_c_per_mm", "tip_error_loo_mm", "rmse_loo_mm", "tip_error_fit_mm", "rmse_fit_mm", "rmse_3d_mm",
                "tip_distance_3d_mm", "tip_error_true_theta0_mm", "rmse_true_theta0_mm", "theta0_loo_sd_deg",
                "tip_radius95_loo_mm"])
    for r in results:
        # kappa_c: one value per layer, semicolon-separated; empty for the baselines
        w.writerow([r.scenario.name, r.trial.index, r.calibration, r.method, f"{r.theta0_loo_deg:.6g}",
                    f"{r.theta0_deg:.6g}", f"{math.degrees(r.trial.insertion.theta0_rad):.6g}",
                    ";".join(f"{v:.6g}" for v in r.shape.kappa_c)]
                   + [f"{v:.6g}" for v in (r.errors_loo.tip_error_mm, r.errors_loo.rmse_mm, r.errors.tip_error_mm,
                                           r.errors.rmse_mm, r.errors_3d.rmse_3d_mm, r.errors_3d.tip_distance_mm,
                                           r.errors_true_theta0.tip_error_mm, r.errors_true_theta0.rmse_mm,
                                           r.theta0_loo_sd_deg, getattr(r.shape_loo, "tip_radius95_mm", math.nan))])
    return buf.getvalue()


# ------------------------------------------------------------------------------------------- figures
_COLOURS = {"jig": "black", "beam": "tab:blue"}
_MARKERS = {"jig": "o", "beam": "s"}


def _picked(results, sc, n=5):
    trials = sorted({r.trial.index for r in results if r.scenario == sc})
    return trials[:n]


def _get(results, sc, idx, c, m):
    for r in results:
        if r.scenario == sc and r.trial.index == idx and r.calibration == c and r.method == m:
            return r
    return None


def _margins(fig, rows: int) -> None:
    # fixed margins: tight_layout would cost a full extra draw of every axis
    height = fig.get_figheight()
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.45 / height, top=1 - 0.8 / height,
                        hspace=0.35 if rows > 1 else 0.2, wspace=0.22)


def _curvature_figure(results, sc, path):
    from matplotlib.figure import Figure

    picks = _picked(results, sc)
    fig = Figure(figsize=(10, 2.1 * len(picks) + 0.6))
    axes = fig.subplots(len(picks), 2, squeeze=False, sharex=True)
    for row, idx in enumerate(picks):
        for col, (comp, name) in enumerate(((0, "ω_x"), (1, "ω_y"))):
            ax = axes[row, col]
            truth = _get(results, sc, idx, "jig", "model").trial.rod
            ax.plot(truth.s_mm, truth.curvature[:, comp] * 1e3, color="0.6", lw=1, ls=":", label="true (simulation)")
            for c in CALIBRATIONS:
                r = _get(results, sc, idx, c, "model")
                ax.plot(r.shape.s_mm, r.shape.curvature[:, comp] * 1e3, color=_COLOURS[c], lw=1.4, label=f"model ({c})")
                ax.plot(r.shape.aa_s_mm, r.shape.measured[:, comp] * 1e3, _MARKERS[c], mfc="none",
                        color=_COLOURS[c], label=f"FBG ({c})")
            ax.set_ylabel(f"{name} [1/m]")
            ax.set_title(f"trial {idx}", fontsize=8, loc="left")
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("s [mm]")
    axes[0, 1].legend(fontsize=7, loc="best")
    fig.suptitle(f"Curvature along the needle, {sc.title} (cf. Fig. 7 / 11)")
    _margins(fig, len(picks))
    return _write_fig(path, fig)


def _shape_figure(results, sc, path):
    from matplotlib.figure import Figure

    picks = _picked(results, sc)
    fig = Figure(figsize=(10, 2.1 * len(picks) + 0.6))
    axes = fig.subplots(len(picks), 2, squeeze=False, sharex=True)
    for row, idx in enumerate(picks):
        ref = _get(results, sc, idx, "jig", "model")
        for col, (comp, name) in enumerate(((1, "y"), (0, "x"))):
            ax = axes[row, col]
            if comp == 1:
                tz, tv = ref.trial.truth_yz[::3, 0], ref.trial.truth_yz[::3, 1]
                ax.plot(tz, tv, "o", ms=3, mfc="none", color="tab:green", label="truth (image)")
            else:
                tz, tv = ref.trial.truth_xyz[::3, 2], ref.trial.truth_xyz[::3, 0]
                ax.plot(tz, tv, "o", ms=3, mfc="none", color="tab:green", label="truth (3D)")
            for c in CALIBRATIONS:
                r = _get(results, sc, idx, c, "model")
                pos = r.shape_loo.positions_mm
                ax.plot(pos[:, 2], pos[:, comp], color=_COLOURS[c], lw=1.4, label=f"model ({c})")
            pos = _get(results, sc, idx, "jig", "interpolation").shape_loo.positions_mm
            ax.plot(pos[:, 2], pos[:, comp], color="tab:red", ls="--", lw=1.2, label="interpolation (jig)")
            ax.set_ylabel(f"{name} [mm]")
            ax.set_title(f"trial {idx}, {name}z plane", fontsize=8, loc="left")
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("z [mm]")
    axes[0, 0].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"Needle shapes, {sc.title} (cf. Fig. 9 / 12), theta0 from the other trials")
    _margins(fig, len(picks))
    return _write_fig(path, fig)


def _kc_figure(results, scenarios, path):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4))
    ax, ax2 = fig.subplots(1, 2)
    for t, colour in (("soft", "tab:blue"), ("hard", "tab:red")):
        ds = sorted(sc.depth_mm for sc in scenarios if sc.tissue == t)
        if len(ds) < 2:
            continue
        mean, std = [], []
        for d in ds:
            kc = [r.shape.kappa_c[0] for r in results if r.scenario == Scenario(t, d) and r.method == "model"
                  and r.calibration == "jig"]
            mean.append(np.mean(kc))
            std.append(np.std(kc, ddof=1))
        ax.errorbar(ds, mean, yerr=std, fmt="o", color=colour, capsize=3, label=f"{t}: fitted kc")
        if 90.0 in ds:
            k90 = mean[ds.index(90.0)]
            grid = np.linspace(min(ds), max(ds), 50)
            for p, ls in ((0, ":"), (1, "-"), (2, "--")):
                ax.plot(grid, k90 * (grid / 90.0) ** p, ls, color=colour, lw=0.8, label=f"{t}: kc ~ L^{p}")
    ax.set_xlabel("L [mm]")
    ax.set_ylabel("kc [1/mm]")
    ax.set_title("kc against insertion depth (jig)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    for d, ls in ((60.0, ":"), (90.0, "-"), (120.0, "--")):
        sc = Scenario("soft", d)
        if sc not in scenarios:
            continue
        r = _get(results, sc, 1, "jig", "model")
        pos = r.shape_loo.positions_mm
        ax2.plot(pos[:, 2], pos[:, 1], ls, color="black", label=f"model, L = {d:g}")
        ax2.plot(r.trial.truth_yz[::4, 0], r.trial.truth_yz[::4, 1], "o", ms=3, mfc="none", color="tab:green")
    ax2.set_xlabel("z [mm]")
    ax2.set_ylabel("y [mm]")
    ax2.set_title("soft tissue, trial 1 at each depth (circles: truth)")
    ax2.legend(fontsize=7)
    ax2.grid(alpha=0.3)
    fig.suptitle("Fig. 10 analog")
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.13, top=0.86, wspace=0.25)
    return _write_fig(path, fig)


def _figures(results, folder: Path, scenarios) -> list[Path]:
    out = []
    for t, (fc, fs) in (("soft", ("fig7", "fig9")), ("soft-hard", ("fig11", "fig12"))):
        sc = Scenario(t, 90.0)
        if sc in scenarios:
            out.append(_curvature_figure(results, sc, folder / f"{fc}_curvature_{t}.png"))
            out.append(_shape_figure(results, sc, folder / f"{fs}_shapes_{t}.png"))
    if sum(1 for sc in scenarios if sc.tissue == "soft") >= 2:
        out.append(_kc_figure(results, scenarios, folder / "fig10_kappa_c_vs_L.png"))
    return out
