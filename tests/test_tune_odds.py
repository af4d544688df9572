"""tools/tune_odds.py: the offline mixture the default's odds are tuned on is the kernel's, and it runs."""
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from needleshape import accuracy as acc
from needleshape import bayesian as bz

_PATH = Path(__file__).resolve().parents[1] / "tools" / "tune_odds.py"


@pytest.fixture(scope="module")
def tune():
    spec = importlib.util.spec_from_file_location("tune_odds", _PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def cached(tune, tmp_path_factory):
    out = tmp_path_factory.mktemp("tune") / "s7.npz"
    tune.main(["cache", "--seed", "7", "--n", "2", "--truths", "AB", "--families", "paper-90", "two-layers",
               "four-aa", "-o", str(out)])
    return out


def test_offline_mixture_is_the_kernels_tip(tune, cached):
    # the tuning scores odds by the evidence-weighted mean of the regimes' own tips; that must be the default's
    # tip (the mixture's mean profile integrated once), else the tuned odds optimise something else
    names = [p.name for p in bz.DEFAULT_PRIOR]
    cases = tune.Cases([str(cached)], names, lambda t, f, n_aa: n_aa < 4)
    assert len(cases) == 8 and np.isinf(cases.ev).any()  # two-layers uses the layered regime, paper-90 does not
    offline = cases.errors(np.log([p.weight for p in bz.DEFAULT_PRIOR]), bz.EVIDENCE_TEMPERATURE)
    kernel = []
    for truth in "AB":
        for fam in ("paper-90", "two-layers"):
            for c in acc.draw_cases(fam, truth, 2, 7):
                r = bz.bayesian_shape(c.needle, c.curvatures, c.depth_mm, theta0_deg=c.theta0_deg, tissue=c.tissue,
                                      rotations=c.rotations, noise_pm=c.noise_pm)
                kernel.append(np.linalg.norm(r.tip_mm - c.truth.tip_mm))
    assert np.allclose(np.sort(offline), np.sort(kernel), atol=2e-3)
    assert offline.mean() == pytest.approx(np.mean(kernel), abs=1e-3)


def test_fit_and_loto_run_and_keep_unused_odds(tune, cached, capsys):
    tune.main(["fit", str(cached), "--truths", "AB", "--layout", "4"])
    out = capsys.readouterr().out
    fitted = json.loads(out.strip().splitlines()[-1])
    four = {p.name: p.weight for p in bz.DEFAULT_PRIOR_4AA}
    for name in ("cut path", "cut path, free tip", "layered path"):  # no 4-AA case is turned or layered
        assert fitted["weights"][name] == pytest.approx(four[name] / four["loaded"], rel=1e-2)
    tune.main(["loto", str(cached), "--test", str(cached), "--truths", "AB"])
    assert "A left out" in capsys.readouterr().out


def test_cache_does_not_overwrite(tune, cached):
    before = cached.read_bytes()
    with pytest.raises(SystemExit):
        tune.main(["cache", "--seed", "7", "--n", "1", "-o", str(cached)])
    assert cached.read_bytes() == before


@pytest.mark.parametrize("argv, says", [
    (["cache", "--seed", "7", "--n", "1", "-o", "{tmp}/s7"], "must be a .npz file"),  # np.savez would write s7.npz
    (["cache", "--seed", "7", "--n", "1", "--truths", "AX", "-o", "{tmp}/s.npz"], "unknown truth model or family: X"),
    (["cache", "--seed", "7", "--n", "1", "--families", "paper-90", "nine", "-o", "{tmp}/s.npz"],
     "unknown truth model or family: nine"),
    (["cache", "--seed", "7", "--n", "1", "-o", "{tmp}/missing/s.npz"], "s.npz"),
    (["fit", "{tmp}/none.npz"], "none.npz"),
])
def test_bad_input_is_one_line_and_writes_nothing(tune, tmp_path, capsys, argv, says):
    with pytest.raises(SystemExit) as exc:
        tune.main([a.format(tmp=tmp_path) for a in argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert says in err[-1] and "Traceback" not in "\n".join(err)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.one_of(st.binary(max_size=400), st.sampled_from([b"PK\x03\x04" + b"\0" * 40, b"\x93NUMPY"])))
def test_fuzz_a_cached_file_is_refused_in_one_line(tune, tmp_path_factory, data):
    path = tmp_path_factory.mktemp("fz") / "s.npz"
    path.write_bytes(data)
    with pytest.raises(SystemExit) as exc:
        tune.main(["fit", str(path)])
    assert exc.value.code == 2


def test_lost_peak_odds_are_tuned_on_the_kernels_tip_with_a_peak_lost(tune, tmp_path):
    # cache --lose-peak keeps the cases that lose a peak; the mixture at the lost-peak odds and T is the default's
    # tip on those readings (the kernel picks DEFAULT_PRIOR_LOST when an AA inside is not read)
    out = tmp_path / "l7.npz"
    tune.main(["cache", "--seed", "7", "--n", "3", "--truths", "AB", "--families", "paper-90", "depth-sweep",
               "--lose-peak", "-o", str(out)])
    names = [p.name for p in bz.DEFAULT_PRIOR_LOST]
    cases = tune.Cases([str(out)], names, lambda t, f, n_aa: n_aa < 4)
    offline = cases.errors(np.log([p.weight for p in bz.DEFAULT_PRIOR_LOST]), bz.EVIDENCE_TEMPERATURE_LOST)
    kernel = []
    for truth in "AB":
        for fam in ("paper-90", "depth-sweep"):
            for c in acc.peak_lost(acc.draw_cases(fam, truth, 3, 7), 7):
                if not np.isnan(c.curvatures).any():
                    continue  # one AA inside: nothing to lose
                r = bz.bayesian_shape(c.needle, c.curvatures, c.depth_mm, theta0_deg=c.theta0_deg, noise_pm=c.noise_pm)
                assert "left out (lost peak)" in r.message
                kernel.append(np.linalg.norm(r.tip_mm - c.truth.tip_mm))
    assert len(cases) == len(kernel) >= 8
    assert np.allclose(np.sort(offline), np.sort(kernel), atol=2e-3)
