"""Re-tune the default's regime odds and evidence temperature on the accuracy harness, offline.

The default (``needleshape.bayesian``) is a mixture of regimes whose tip is, to ~1e-3 mm, the mean of the
regimes' own tips weighed by prior odds x evidence^(1/T). So once each case's regime tips and log evidences
are cached, odds and T can be fitted in seconds instead of re-running the kernel. This is how
``DEFAULT_PRIOR``'s weights, ``EVIDENCE_TEMPERATURE`` and ``DEFAULT_PRIOR_4AA`` were set (docs/accuracy.md,
"What was tuned on what"); the regimes' scales and the error bar still need the kernel.

    # per case: every default regime's tip and log evidence, the older methods' tips, the truth (minutes)
    python tools/tune_odds.py cache --seed 100 --cache ~/.cache/needleshape/accuracy -o s100.npz
    python tools/tune_odds.py cache --seed 1 -o s1.npz
    python tools/tune_odds.py cache --seed 0 -o s0.npz
    # fit the 3-AA odds on seeds 100 and 1 and score them on seed 0 (the 4-AA family has its own odds)
    python tools/tune_odds.py fit s100.npz s1.npz --test s0.npz
    python tools/tune_odds.py fit s100.npz s1.npz --test s0.npz --layout 4
    # the odds with a peak lost (DEFAULT_PRIOR_LOST): the same on caches of --lose-peak cases
    python tools/tune_odds.py cache --seed 100 --lose-peak -o l100.npz   # and seeds 1, 0
    python tools/tune_odds.py fit l100.npz l1.npz --test l0.npz
    # each truth left out of the fit in turn, scored on its seed-0 cases: what an unseen tissue may expect
    python tools/tune_odds.py loto s100.npz s1.npz --test s0.npz

The objective is the issue's targets made smooth: a soft maximum (power 8) of each row's ratio to the best
older method over 1.1 and of each truth's average ratio over 0.85, plus 0.3 x the mean log ratio and a small
ridge on the log odds (the 4-AA fit: the rows only, with a pull to the current odds).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from needleshape import accuracy as acc
from needleshape import bayesian as bz
from needleshape._io import atomic_write_bytes, check_outputs
from needleshape.errors import NeedleShapeError

OLDER = ("lie-group", "interpolation", "constant-curvature")


def cache(args) -> None:
    names = [p.name for p in bz.DEFAULT_PRIOR]
    rows = []
    t0 = time.time()
    for truth in args.truths:
        for family in args.families:
            cases = acc.draw_cases(family, truth, args.n, args.seed, cache_dir=args.cache)
            if args.lose_peak:  # only the cases that lose one: their odds are DEFAULT_PRIOR_LOST's
                cases = [c for c in acc.peak_lost(cases, args.seed) if np.isnan(c.curvatures).any()]
            for case in cases:
                kw = dict(theta0_deg=case.theta0_deg, tissue=case.tissue, rotations=case.rotations,
                          noise_pm=case.noise_pm)
                used, ev = bz._regime_log_evidence(case.needle, case.curvatures, case.depth_mm, **kw)
                e = np.full(len(names), -np.inf)
                tips = np.zeros((len(names), 3))
                for p in bz.DEFAULT_PRIOR:
                    if p.name in used:
                        j = names.index(p.name)
                        e[j] = ev[used.index(p.name)]
                        tips[j] = bz.bayesian_shape(case.needle, case.curvatures, case.depth_mm, prior=(p,), **kw).tip_mm
                older = np.array([acc.CURRENT_METHODS[m](case).positions_mm[-1] for m in OLDER])
                rows.append((truth, family, case.index, case.needle.n_aa, e, tips, older, case.truth.tip_mm))
            print(f"{truth} {family}: {time.time() - t0:.0f} s", file=sys.stderr, flush=True)
    t, f, i, n_aa, e, tips, older, tr = zip(*rows)
    buf = io.BytesIO()  # written whole or not at all (savez to a path would also append .npz to other names)
    np.savez_compressed(buf, names=np.array(names), truth=np.array(t), family=np.array(f), index=np.array(i),
                        n_aa=np.array(n_aa), log_evidence=np.array(e), tips=np.array(tips), older=np.array(older),
                        true_tip=np.array(tr), seed=args.seed)
    atomic_write_bytes(args.output, buf.getvalue())
    print(f"wrote {args.output}: {len(rows)} cases", file=sys.stderr)


class Cases:
    """Cached cases of one or more files, restricted to the regimes ``names`` and the rows kept."""

    def __init__(self, paths: list[str], names: list[str], keep=lambda truth, family, n_aa: True):
        parts = []
        for path in paths:
            d = np.load(path)
            cols = [list(d["names"]).index(n) for n in names]
            m = np.array([keep(t, f, n) for t, f, n in zip(d["truth"], d["family"], d["n_aa"])], dtype=bool)
            parts.append((f"{path}", d["truth"][m], d["family"][m], d["log_evidence"][m][:, cols], d["tips"][m][:, cols],
                          d["older"][m], d["true_tip"][m]))
        self.row_keys = sorted({(p, t, f) for p, ts, fs, *_ in parts for t, f in zip(ts, fs)})
        index = {k: j for j, k in enumerate(self.row_keys)}
        self.rows = np.concatenate([[index[(p, t, f)] for t, f in zip(ts, fs)] for p, ts, fs, *_ in parts]).astype(int)
        self.ev = np.concatenate([x[3] for x in parts])
        self.tips = np.concatenate([x[4] for x in parts])
        self.true_tip = np.concatenate([x[6] for x in parts])
        self.older_err = np.linalg.norm(np.concatenate([x[5] for x in parts]) - self.true_tip[:, None, :], axis=2)
        # fixed per file: rows per (file, truth), and each row's older methods' means (the objective runs thousands of times)
        self.truth_rows = {key: [j for j, k in enumerate(self.row_keys) if k[:2] == key]
                           for key in sorted({k[:2] for k in self.row_keys})}
        n = len(self.row_keys)
        self._count = np.bincount(self.rows, minlength=n)
        self._older_mean = np.stack([np.bincount(self.rows, self.older_err[:, m], n) / self._count
                                     for m in range(len(OLDER))], axis=1)

    def __len__(self) -> int:
        return len(self.rows)

    def errors(self, log_odds: np.ndarray, temperature: float) -> np.ndarray:
        """Each case's tip error (mm) of the mixture with these odds (log, per regime) and T."""
        a = self.ev / temperature + log_odds
        a = np.exp(a - a.max(axis=1, keepdims=True))
        a /= a.sum(axis=1, keepdims=True)
        return np.linalg.norm(np.einsum("nr,nrc->nc", a, self.tips) - self.true_tip, axis=1)

    def table(self, log_odds, temperature):
        """Per row (file, truth, family): ratio to the best older method; per (file, truth): the average's."""
        mean = np.bincount(self.rows, self.errors(log_odds, temperature), len(self.row_keys)) / self._count
        older = self._older_mean
        ratio = mean / older.min(axis=1)
        averages = {key: mean[js].mean() / older[js].mean(axis=0).min() for key, js in self.truth_rows.items()}
        return ratio, averages


def _pack(prior) -> tuple[list[str], np.ndarray]:
    names = [p.name for p in prior]
    w = np.array([p.weight for p in prior])
    return names, np.log(w / w[0])


def fit_odds(cases: Cases, x0: np.ndarray, rows_only: bool, pull: float = 0.0) -> np.ndarray:
    """x = (log odds of regimes 1.., relative to regime 0; log T), minimising the smooth targets.

    Regimes that no case uses (rotations, layers) keep their odds in ``x0``: the cases say nothing of them.
    """
    used = np.r_[np.isfinite(cases.ev).any(axis=0)[1:], True]

    def full(x):
        return np.where(used, x, x0)

    def objective(x):
        x = full(x)
        ratio, averages = cases.table(np.r_[0.0, x[:-1]], np.exp(x[-1]))
        z = ratio / 1.1 if rows_only else np.r_[ratio / 1.1, np.array(list(averages.values())) / 0.85]
        return (np.mean(z**8) ** 0.125 + 0.3 * np.mean(np.log(ratio)) + 1e-4 * np.mean(x[:-1][used[:-1]] ** 2)
                + pull * np.mean((x - x0)[used] ** 2))

    r = minimize(objective, x0, method="L-BFGS-B", options=dict(maxiter=300))
    r = minimize(objective, r.x, method="Nelder-Mead", options=dict(maxiter=5000, xatol=1e-3, fatol=1e-7, adaptive=True))
    return full(minimize(objective, r.x, method="Powell", options=dict(xtol=1e-3)).x)


def _layout_keep(layout: int, truths: str):
    four = layout == 4
    return lambda t, f, n_aa: str(t) in truths and (n_aa >= 4) == four


def _report(tag: str, cases: Cases, log_odds, temperature) -> None:
    ratio, averages = cases.table(log_odds, temperature)
    over = [f"{k[1]} {k[2]} {r:.2f}" for k, r in zip(cases.row_keys, ratio) if r > 1.1]
    avg = " ".join(f"{t}:{a:.2f}" for (_, t), a in averages.items())
    print(f"{tag}: rows over 1.1x {len(over)} (max {ratio.max():.2f}); averages {avg}")
    if over:
        print("    " + ", ".join(over))


def fit(args) -> None:
    prior, temperature = (bz.DEFAULT_PRIOR_4AA, bz.EVIDENCE_TEMPERATURE_4AA) if args.layout == 4 else \
        (bz.DEFAULT_PRIOR, bz.EVIDENCE_TEMPERATURE)
    names, lw = _pack(prior)
    keep = _layout_keep(args.layout, args.truths)
    train = Cases(args.train, names, keep)
    x0 = np.r_[lw[1:], np.log(temperature)]
    x = fit_odds(train, x0, rows_only=args.layout == 4, pull=1e-3 if args.layout == 4 else 0.0)
    _report("now, train", train, lw, temperature)
    _report("fit, train", train, np.r_[0.0, x[:-1]], np.exp(x[-1]))
    if args.test:
        test = Cases([args.test], names, _layout_keep(args.layout, "ABCDEFGHIJ"))
        _report("now, test", test, lw, temperature)
        _report("fit, test", test, np.r_[0.0, x[:-1]], np.exp(x[-1]))
    odds = dict(zip(names, (float(f"{v:.3g}") for v in np.exp(np.r_[0.0, x[:-1]]))))
    print(json.dumps({"weights": odds, "temperature": round(float(np.exp(x[-1])), 4)}))


def loto(args) -> None:
    names, lw = _pack(bz.DEFAULT_PRIOR)
    x0 = np.r_[lw[1:], np.log(bz.EVIDENCE_TEMPERATURE)]
    for held in args.truths:
        train = Cases(args.train, names, _layout_keep(3, args.truths.replace(held, "")))
        test = Cases([args.test], names, _layout_keep(3, held))
        x = fit_odds(train, x0, rows_only=False)
        _report(f"{held} left out", test, np.r_[0.0, x[:-1]], np.exp(x[-1]))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    c = sub.add_parser("cache", help="per case: the regimes' tips and log evidence")
    c.add_argument("--seed", type=int, required=True)
    c.add_argument("--n", type=int, default=30)
    c.add_argument("--truths", default="ABCDEFGHIJ")
    c.add_argument("--families", nargs="+", default=list(acc.FAMILIES))
    c.add_argument("--cache", default=None, help="the harness's case cache (default: its own)")
    c.add_argument("--lose-peak", action="store_true",
                   help="one peak lost per case (accuracy.peak_lost), only the cases that lose one")
    c.add_argument("-o", "--output", required=True)
    for name, help_ in (("fit", "fit the odds and T"), ("loto", "leave each truth out of the fit in turn")):
        p = sub.add_parser(name, help=help_)
        p.add_argument("train", nargs="+")
        p.add_argument("--test", required=name == "loto")
        p.add_argument("--truths", default="ABCDEFGHIJ")
        if name == "fit":
            p.add_argument("--layout", type=int, choices=(3, 4), default=3,
                           help="3: DEFAULT_PRIOR on every family but the 4-AA needle's; 4: DEFAULT_PRIOR_4AA on it")
    args = ap.parse_args(argv)
    try:
        if args.command == "cache":  # the output, before minutes of work
            if Path(args.output).suffix != ".npz":
                ap.error(f"{args.output}: the output must be a .npz file")
            if Path(args.output).exists():
                ap.error(f"{args.output} exists: not overwritten")
            check_outputs([args.cache], [args.output])
        unknown = [t for t in args.truths if t not in acc.TRUTH_MODELS]
        unknown += [f for f in getattr(args, "families", ()) if f not in acc.FAMILIES]
        if unknown:
            ap.error(f"unknown truth model or family: {', '.join(unknown)} (truths {''.join(acc.TRUTH_MODELS)}, "
                     f"families {', '.join(acc.FAMILIES)})")
        {"cache": cache, "fit": fit, "loto": loto}[args.command](args)
    except (NeedleShapeError, OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile) as exc:  # a bad truth, family, file: one line
        ap.exit(2, f"tune_odds.py {args.command}: {exc}\n")


if __name__ == "__main__":
    main()
