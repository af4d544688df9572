"""The method registry (needleshape.methods), the streams, and the lab's weights convention."""

import json
import shutil

import numpy as np
import pytest

from needleshape import baselines, estimate, methods, rod
from needleshape.cli import main
from needleshape.errors import EstimationError
from needleshape.needle import Needle, example_needle, fit_to_lab_weights, lab_to_fit_weights


def model_curvatures(needle, eta, depth):
    s = needle.aa_s_mm(depth)
    sol = rod.integrate(eta[:3], eta[3], depth, needle.stiffness, ds_mm=0.01)
    k = np.stack([np.interp(s, sol.s_mm, sol.curvature[:, j]) for j in range(2)], axis=1)
    k[s <= 0] = 0.0
    return k


def test_registry_names_the_methods_and_the_default():
    assert {"lie-group", "interpolation", "constant-curvature"} <= set(methods.METHODS)
    assert methods.DEFAULT_METHOD in methods.METHODS
    assert methods.METHODS["lie-group"] is estimate.estimate_shape
    assert methods.METHODS["interpolation"] is baselines.interpolation_shape


def test_streams_give_what_the_functions_give():
    n = example_needle()
    k = model_curvatures(n, np.array([0.002, 0.0005, 0.0, 0.0018]), 90.0)
    for name, fn in methods.METHODS.items():
        stream = methods.estimator(name, n, ds_mm=0.5)
        a = stream.update(k, 90.0)
        b = fn(n, k, 90.0, ds_mm=0.5)
        assert a.method == b.method == name
        np.testing.assert_allclose(a.positions_mm, b.positions_mm, atol=1e-9)
        stream.reset()
        np.testing.assert_allclose(stream.update(k, 90.0).positions_mm, b.positions_mm, atol=1e-9)


def test_unknown_methods_and_options_are_refused():
    n = example_needle()
    with pytest.raises(EstimationError, match="unknown method 'magic'"):
        methods.estimator("magic", n)
    with pytest.raises(EstimationError, match="takes no option solver"):
        methods.estimator("lie-group", n, solver="scipy")  # the stream runs the compiled solver only
    with pytest.raises(EstimationError, match="takes no option kappa_c"):
        methods.estimator("interpolation", n, kappa_c=0.001)
    with pytest.raises(EstimationError, match="takes no option intrinsic"):
        methods.estimate_shape(n, np.zeros((3, 2)), 90.0, method="constant-curvature", intrinsic=None)
    assert "kappa_c" in methods.method_options("lie-group")


def test_sense_and_bench_use_the_default(tmp_path, capsys):
    from needleshape.cli.sense import default_example

    needle, fbg_log, ref = default_example()
    pj = tmp_path / "p.json"
    assert main(["sense", "--needle", needle, fbg_log, "--reference", ref, "--depth", "90", "-o", str(tmp_path / "s.csv"),
                 "--params-json", str(pj)]) == 0
    params = json.loads(pj.read_text())
    assert params["method"] == methods.DEFAULT_METHOD
    assert "tip_radius95_mm" in params
    capsys.readouterr()
    assert main(["bench", "-n", "20", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["method"] == methods.DEFAULT_METHOD
    assert main(["bench", "-n", "20", "--json", "--method", "interpolation"]) == 0
    assert json.loads(capsys.readouterr().out)["method"] == "interpolation"


# ------------------------------------------------------------------------------------------ lab weights
def test_lab_weights_convert_to_squared_normalised(shared_data):
    path = shared_data / "needles" / "needle_params_2022-10-10_Jig-Calibration_all_weights.json"
    raw = json.loads(path.read_text())
    lab = np.array(list(raw["weights"].values()))
    n = Needle.from_file(path)
    # the lab's code: AA j's squared residual times (w_j / sum w)^2
    np.testing.assert_allclose(n.weights, (lab / lab.sum()) ** 2, rtol=1e-15)
    np.testing.assert_allclose(lab_to_fit_weights(fit_to_lab_weights(n.weights)), n.weights, rtol=1e-12)


def test_lab_weights_enter_the_cost_as_the_lab_computes_it(shared_data):
    path = shared_data / "needles" / "needle_params_2022-10-10_Jig-Calibration_all_weights.json"
    lab = np.array(list(json.loads(path.read_text())["weights"].values()))
    n = Needle.from_file(path)
    rng = np.random.default_rng(2)
    depth = 160.0
    k = model_curvatures(n, np.array([0.002, 0.0005, 0.0, 0.002]), depth) + 3e-5 * rng.standard_normal((n.n_aa, 2))
    res = estimate.estimate_shape(n, k, depth)
    # by hand: the model's curvature at the AAs, the lab's weights, the lab's cost
    model = np.stack([np.interp(res.aa_s_mm, res.s_mm, res.curvature[:, j]) for j in range(2)], axis=1)
    w = (lab / lab.sum()) ** 2
    by_hand = 0.5 * np.sum(w[res.aa_index][:, None] * (model - res.measured) ** 2)
    assert res.cost == pytest.approx(by_hand, rel=1e-4)
    # ... which is not what the file's values as needleshape weights would give
    plain = estimate.estimate_shape(n, k, depth, weights=lab)
    assert not np.allclose(plain.eta, res.eta, rtol=1e-3)


def test_lab_file_with_weights_round_trips_key_for_key(shared_data, tmp_path):
    src = shared_data / "needles" / "needle_params_2022-10-10_Jig-Calibration_all_weights.json"
    copy = tmp_path / "lab.json"
    shutil.copy(src, copy)
    n = Needle.from_file(copy)
    out = n.save(tmp_path / "again.json", format="jhu")
    assert json.loads(out.read_text()) == json.loads(src.read_text())
    # through needleshape's own format (which stores its own weights) and back
    own = Needle.from_file(n.save(tmp_path / "own.json"))
    np.testing.assert_array_equal(own.weights, n.weights)
    assert json.loads(own.save(tmp_path / "back.json", format="jhu").read_text())["weights"] == \
        json.loads(src.read_text())["weights"]
    # changed weights are written in the lab's convention, so the lab's code reads what we fit
    changed = n.with_calibration(n.calibration, weights=np.array([0.1, 0.2, 0.3, 0.4]))
    back = Needle.from_file(changed.save(tmp_path / "changed.json", format="jhu"))
    np.testing.assert_allclose(back.weights / back.weights.sum(), changed.weights / changed.weights.sum(), rtol=1e-12)
