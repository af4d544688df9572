"""Layered tissue (eq. 3 generalised), kappa_c scaling, theta0 fitting, rotations, tissue files, CLI."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

from needleshape import evaluate, fbg, rod
from needleshape import simulate as sm
from needleshape import tissue as T
from needleshape.cli import main
from needleshape.errors import InputFileError, NeedleShapeError
from needleshape.estimate import ShapeEstimator, estimate_shape
from needleshape.needle import example_needle

L = 90.0


@pytest.fixture(scope="module")
def needle():
    return example_needle()


def omega0(intrinsic, kc, s):
    return np.einsum("i,ijk->jk", np.asarray(kc, float), intrinsic.basis(np.asarray(s, float)))


@dataclass(frozen=True)
class Profile:
    """A prescribed curvature profile (linear interpolation) as a one-parameter intrinsic: a test truth."""

    knots: np.ndarray
    values: np.ndarray
    n_params: int = 1

    def basis(self, s):
        s = np.asarray(s, float).reshape(-1)
        out = np.zeros((1, s.size, 3))
        for j in range(3):
            out[0, :, j] = np.interp(s, self.knots, self.values[:, j])
        return out


# ------------------------------------------------------------------------------------------ the basis
def test_one_layer_is_eq2_exactly(needle):
    s = np.linspace(0.0, L, 181)
    single = rod.SingleLayer(L).basis(s)
    for scaling in ("constant", "linear"):  # linear at the reference depth is a factor of 1
        t = T.Tissue((T.Layer("soft", 0.002),), scaling=scaling)
        b = t.intrinsic(L).basis(s)
        np.testing.assert_allclose(b, single, rtol=1e-13, atol=1e-16)
    k = np.array([[1.2e-3, 1e-5], [2e-4, -2e-5], [5e-5, 1e-5]])
    ref = estimate_shape(needle, k, L)
    ours = T.estimate_in_tissue(needle, k, L, T.Tissue((T.Layer("soft", 0.002),)), fit_kappa_c=True)
    np.testing.assert_allclose(ours.kappa_c, ref.kappa_c, rtol=1e-9)
    np.testing.assert_allclose(ours.positions_mm, ref.positions_mm, atol=1e-9)


def test_two_layers_is_eq3_exactly():
    s_star, k1, k2 = 41.3, 0.0017, 0.0027
    s = np.linspace(0.0, L, 361)
    eq3 = np.where(s <= s_star, k1 * ((s_star - s) / L) ** 2 + k2 * (1 - s_star / L) * (1 + s_star / L - 2 * s / L),
                   k2 * (1 - s / L) ** 2)
    w0 = omega0(T.layered_intrinsic(L, [s_star]), [k1, k2], s)
    np.testing.assert_allclose(w0[:, 0], eq3, rtol=1e-13, atol=1e-18)
    assert np.all(w0[:, 1:] == 0)


def test_omega0_and_its_slope_continuous_at_every_boundary():
    rng = np.random.default_rng(3)
    bounds = np.sort(rng.uniform(5, 85, size=4))
    kc = rng.uniform(0.001, 0.004, size=5)
    intr = T.layered_intrinsic(L, bounds, scales=rng.uniform(0.3, 1.5, size=5))
    eps = 1e-9
    for b in bounds:
        left, mid, right = omega0(intr, kc, [b - eps, b, b + eps])[:, 0]
        assert abs(right - left) < 1e-9 * abs(mid) + 1e-12
        # one-sided slopes agree (C^1): the basis is built from x_+^2
        h = 1e-3
        sl = (omega0(intr, kc, [b])[0, 0] - omega0(intr, kc, [b - h])[0, 0]) / h
        sr = (omega0(intr, kc, [b + h])[0, 0] - omega0(intr, kc, [b])[0, 0]) / h
        assert abs(sl - sr) < 1e-3 * abs(sl) + 1e-9
    # a sanity check that the test can fail: a jump in kc alone (no beam analogy) is discontinuous
    naive = np.where(np.linspace(0, L, 3) < bounds[0], kc[0], kc[1])
    assert naive[0] != naive[-1]


def test_boundaries_where_the_single_layer_shape_reaches_z_star():
    t = T.Tissue((T.Layer("gel", 0.004, 30.0), T.Layer("tissue", 0.003, 25.0), T.Layer("gel2", 0.002)))
    th = 1.5
    s_star = t.boundary_arclengths(L, theta0_deg=th)
    kc1 = t.layers[0].kappa_c * L / t.reference_depth_mm
    single = T.layered_intrinsic(L)
    w_init = omega0(single, [kc1], [0.0])[0]
    sol = rod.integrate(w_init, kc1, L, np.ones(3), theta0_rad=math.radians(th), ds_mm=0.05, intrinsic=single)
    z_at = np.interp(s_star, sol.s_mm, sol.positions_mm[:, 2])
    np.testing.assert_allclose(z_at, [30.0, 55.0], atol=1e-4)
    assert np.all(s_star > [30.0, 55.0])  # the needle is bent: more arclength than depth
    lengths = t.layer_lengths(L, s_star)
    assert lengths.sum() == pytest.approx(L)
    # boundaries the tip has not reached are clipped to the tip: zero-length layers
    b40 = t.boundary_arclengths(40.0)
    assert b40[1] == 40.0 and 30.0 < b40[0] < 40.0
    assert t.intrinsic(40.0, reached_only=True).n_params == 2
    assert t.intrinsic(40.0).n_params == 3


# ------------------------------------------------------------------------------------------ scaling
def test_kappa_c_scaling_laws():
    kc = 0.002
    for law, power, expect in (("constant", None, 1.0), ("linear", None, 60 / 90), ("power", 2.0, (60 / 90) ** 2),
                               ("power", 0.5, (60 / 90) ** 0.5)):
        t = T.Tissue((T.Layer("x", kc),), scaling=law, scaling_power=power)
        assert t.effective_kappa_c(60.0)[0] == pytest.approx(kc * expect, rel=1e-12)
        b = t.intrinsic(60.0).basis(np.array([0.0, 20.0]))
        np.testing.assert_allclose(b[0, :, 0], expect * rod.SingleLayer(60.0).basis(np.array([0.0, 20.0]))[0, :, 0])
    t = T.preset("soft-hard-jig")
    lengths = t.layer_lengths(L)
    np.testing.assert_allclose(t.effective_kappa_c(L), t.kappa_c * lengths / 90.0, rtol=1e-12)
    # step one of the paper's procedure is the inverse: effective values at 60 mm -> reference values
    layer = T.layer_from_trials("soft", [0.002 * 60 / 90, 0.0022 * 60 / 90], 60.0)
    assert layer.kappa_c == pytest.approx(0.0021) and layer.kappa_c_std == pytest.approx(np.std([0.002, 0.0022], ddof=1))


def test_layered_fit_fixes_kappa_c_and_stream_keeps_one_parameter_per_layer(needle):
    t = T.preset("soft-hard-beam")
    k = np.array([[1.0e-3, 0.0], [4e-4, 1e-5], [1e-4, 0.0]])
    res = T.estimate_in_tissue(needle, k, L, t)
    np.testing.assert_array_equal(res.kappa_c, t.kappa_c)
    same = T.estimate_layered(needle, k, L, boundaries_mm=[45.0], kappa_c_ref=[0.0020, 0.0032])
    np.testing.assert_allclose(same.positions_mm, res.positions_mm, atol=1e-12)
    est = ShapeEstimator(needle, intrinsic_for_depth=t.intrinsic, kappa_c=t.kappa_c)
    for depth in (30.0, 44.0, 50.0, 90.0):  # crosses the boundary; unreached layers have a zero basis
        r = est.update(k, depth)
        assert r.kappa_c.size == 2 and np.all(np.isfinite(r.positions_mm))


# ------------------------------------------------------------------------------------------ theta0
def test_theta0_recovered_on_a_simulated_trial(needle):
    true_deg = 1.3
    sim = sm.simulate_insertion(needle, sm.tissue_preset("soft"), L, sm.Insertion(theta0_rad=math.radians(true_deg)))
    k = sm.grating_curvatures(sim, needle)
    truth = sm.image_truth(sim, np.random.default_rng(0), noise_mm=0.05)
    fit = T.fit_theta0(lambda th: T.estimate_in_tissue(needle, k, L, T.preset("soft-jig"), theta0_deg=th,
                                                       fit_kappa_c=True), truth)
    assert abs(fit.theta0_deg - true_deg) < 0.1
    assert fit.rmse_mm < 0.15
    assert fit.result.theta0_rad == pytest.approx(math.radians(fit.theta0_deg))
    # a wrong angle is clearly worse (the fit is a minimum)
    worse = evaluate.compare(T.estimate_in_tissue(needle, k, L, None, theta0_deg=fit.theta0_deg + 1.0).positions_mm, truth)
    assert worse.rmse_mm > 2 * fit.rmse_mm
    stat = T.theta0_statistics([fit, 1.0, 1.6])
    assert stat.n == 3 and stat.mean == pytest.approx((fit.theta0_deg + 2.6) / 3)


# ------------------------------------------------------------------------------------------ rotations
def _tangent_angle(frames):
    t = frames[:, :, 2]
    return np.arctan2(-t[:, 1], t[:, 2])  # psi > 0: heading towards -y


def test_180_rotation_mirrors_the_curvature_beyond_its_depth():
    kc, d = 0.003, 60.0
    rots = T.Rotations.from_degrees([(d, 180.0)])
    s = np.linspace(0.0, L, 181)
    plain = T.layered_intrinsic(L)
    turned = T.layered_intrinsic(L, rotations=rots)
    # in the needle's body frame at depth L (where the FBGs measure), the segment cut before the turn flips
    w_plain, w_turned = omega0(plain, [kc], s), omega0(turned, [kc], s)
    np.testing.assert_allclose(w_turned[s < d], -w_plain[s < d], atol=1e-15)
    np.testing.assert_allclose(w_turned[s >= d], w_plain[s >= d], atol=1e-15)
    # in the insertion frame the path cut before the turn is unchanged and bends the other way after it
    sp, pp = T._ideal_shape(plain, np.array([kc]), L, 0.0, None, 0.5)
    shapes = {}
    for name, intr, r in (("plain", plain, None), ("turned", turned, rots)):
        w_init = omega0(intr, [kc], [0.0])[0]
        sol = rod.integrate(w_init, kc, L, np.ones(3), intrinsic=intr, ds_mm=0.5)
        shapes[name] = T.to_insertion_frame(sol, r)
    psi_p, psi_t = _tangent_angle(shapes["plain"].frames), _tangent_angle(shapes["turned"].frames)
    before, after = sp <= d, sp >= d
    np.testing.assert_allclose(psi_t[before], psi_p[before], atol=1e-9)
    i = np.flatnonzero(sp == d)[0]
    np.testing.assert_allclose(psi_t[after], 2 * psi_p[i] - psi_p[after], atol=1e-9)
    np.testing.assert_allclose(shapes["plain"].positions_mm, pp, atol=1e-12)
    assert shapes["turned"].tip_mm[1] > shapes["plain"].tip_mm[1] + 0.1  # the S bends back towards +y


def test_layers_and_rotations_combine():
    t = T.preset("soft-hard-jig")
    rots = T.Rotations.from_degrees([(60.0, 90.0)])
    s = np.linspace(0.0, L, 91)
    plain, turned = t.intrinsic(L).basis(s), t.intrinsic(L, rotations=rots).basis(s)
    beta = np.where(s < 60.0, -math.pi / 2, 0.0)  # body frame at L: the earlier segment is 90 deg behind
    np.testing.assert_allclose(turned[..., 0], plain[..., 0] * np.cos(beta), atol=1e-16)
    np.testing.assert_allclose(turned[..., 1], plain[..., 0] * np.sin(beta), atol=1e-16)
    # before the rotation depth nothing has turned yet
    np.testing.assert_array_equal(t.intrinsic(50.0, rotations=rots).basis(s[s <= 50]), t.intrinsic(50.0).basis(s[s <= 50]))


def test_turned_body_frame_plus_frame_change_equals_the_never_turned_frame(needle):
    """Route 1 (body frame at depth L, then G) against route 2 (the frame that never turned), with u != 0."""
    rots = T.Rotations.from_degrees([(30.0, 90.0), (60.0, 180.0)])
    th, kc = math.radians(2.0), 0.003
    body = T.layered_intrinsic(L, rotations=rots)
    a_l = float(rots.angle_at(L))
    rz = np.array([[math.cos(a_l), -math.sin(a_l), 0], [math.sin(a_l), math.cos(a_l), 0], [0, 0, 1]])
    s = np.linspace(0.0, L, 9001)
    never = Profile(s, np.einsum("ij,nj->ni", rz, omega0(body, [kc], s)))  # directions alpha(s)
    w_world = np.array([0.004, -0.001, 0.0005])
    ref = rod.integrate(w_world, 1.0, L, needle.stiffness, theta0_rad=th, ds_mm=0.5, intrinsic=never)
    sol = rod.integrate(rz.T @ w_world, kc, L, needle.stiffness, theta0_rad=th, ds_mm=0.5, intrinsic=body)
    out = T.to_insertion_frame(sol, rots)
    np.testing.assert_allclose(out.positions_mm, ref.positions_mm, atol=1e-6)
    np.testing.assert_allclose(np.einsum("nij,jk->nik", out.frames, rz.T), ref.frames, atol=1e-8)
    assert np.linalg.norm(sol.positions_mm - ref.positions_mm, axis=1).max() > 1.0  # without G it is wrong


def test_s_shaped_insertions_rotation_aware_beats_single_bend(needle):
    """Truth: a follow-the-leader path (constant-ish bevel curvature, not the model's (1 - s/L)^2), turned 180 deg."""
    rng = np.random.default_rng(7)
    s = np.linspace(0.0, L, 1801)
    aware, single = [], []
    for _ in range(4):
        kb, d = rng.uniform(0.0015, 0.003), rng.uniform(40.0, 60.0)
        th = rng.normal(1.2, 0.4)
        rots = T.Rotations.from_degrees([(d, 180.0)])
        alpha = rots.angle_at(s) + math.radians(rng.normal(0.0, 3.0))
        mag = kb * (1.0 - 0.3 * s / L)
        # the path in the frame that never turned: computed directly, without the module's frame change
        w_path = np.column_stack([mag * np.cos(alpha), mag * np.sin(alpha), np.zeros_like(s)])
        truth = rod.integrate(w_path[0], 1.0, L, needle.stiffness, theta0_rad=math.radians(th), ds_mm=0.05,
                              intrinsic=Profile(s, w_path)).positions_mm[::25]
        # the FBGs turned with the needle: they measure Rot_z(-alpha(L)) w
        a_l = rots.angle_at(L)
        rot = np.array([[math.cos(a_l), math.sin(a_l)], [-math.sin(a_l), math.cos(a_l)]])
        w_aa = Profile(s, w_path).basis(needle.aa_s_mm(L))[0][:, :2]
        k = w_aa @ rot.T + rng.normal(0.0, 2e-5, size=w_aa.shape)
        ra = T.estimate_in_tissue(needle, k, L, None, rotations=rots, theta0_deg=th)
        rs = estimate_shape(needle, k, L, theta0_deg=th)
        aware.append(evaluate.compare(ra.positions_mm, truth, match="arclength").rmse_3d_mm)
        # most generous to the single-bend model: its own frame or turned into the insertion frame
        single.append(min(evaluate.compare(p, truth, match="arclength").rmse_3d_mm
                          for p in (rs.positions_mm, T.to_insertion_frame(rs, rots).positions_mm)))
    aware, single = np.array(aware), np.array(single)
    assert np.all(aware < single)
    assert aware.mean() < 0.3 * single.mean()
    assert aware.mean() < 0.6  # mm


def test_rotations_parsing(tmp_path):
    r = T.parse_rotations("75:-90, 60:180")
    np.testing.assert_allclose(r.depths_mm, [60.0, 75.0])
    np.testing.assert_allclose(np.degrees(r.angles_rad), [180.0, -90.0])
    np.testing.assert_allclose(np.degrees(r.angle_at([10, 60, 70, 80])), [0, 180, 180, 90])
    f = tmp_path / "rot.csv"
    f.write_text("# turned twice\ndepth_mm,angle_deg\n60,180\n75,-90\n")
    g = T.load_rotations(f)
    np.testing.assert_array_equal(g.depths_mm, r.depths_mm)
    assert T.parse_rotations(r.to_text()).angles_rad == pytest.approx(r.angles_rad)
    for bad in ("60", "60:x", "", "-5:90", "60:180:3"):
        with pytest.raises(InputFileError):
            T.parse_rotations(bad)


# ------------------------------------------------------------------------------------------ files
def test_presets_are_table_ii_and_round_trip(tmp_path):
    assert set(T.PRESETS) == {"soft-jig", "hard-jig", "soft-beam", "hard-beam", "soft-hard-jig", "soft-hard-beam"}
    assert T.preset("hard-beam").kappa_c.tolist() == [0.0032]
    sh = T.preset("soft-hard-jig")
    assert sh.kappa_c.tolist() == [0.0017, 0.0027] and sh.boundaries_z_mm.tolist() == [45.0]
    assert sh.reference_depth_mm == 90.0 and sh.scaling == "linear"
    p = sh.save(tmp_path / "t.json")
    assert T.Tissue.from_file(p) == sh
    issue = {"layers": [{"name": "soft", "thickness_mm": 45, "kappa_c": 0.0017}, {"name": "hard", "kappa_c": 0.0027}],
             "kappa_c_reference_depth_mm": 90, "kappa_c_scaling": "linear"}
    (tmp_path / "issue.json").write_text(json.dumps(issue))
    assert T.load_tissue(str(tmp_path / "issue.json")).kappa_c.tolist() == [0.0017, 0.0027]


@pytest.mark.parametrize("content, needle_text", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "JSON object"),
    ('{"layers": []}', "non-empty 'layers'"),
    ('{"layers": [{"name": "a", "kappa_c": -0.001}]}', "kappa_c must be"),
    ('{"layers": [{"name": "a", "kappa_c": "big"}]}', "must be a number"),
    ('{"layers": [{"name": "a"}]}', "no 'kappa_c'"),
    ('{"layers": [{"name": "a", "kappa_c": 0.001, "thickness_mm": 40}]}', "extends to the tip"),
    ('{"layers": [{"name": "a", "kappa_c": 0.001}, {"name": "b", "kappa_c": 0.002}]}', "finite thickness_mm"),
    ('{"layers": [{"name": "a", "kappa_c": 0.001, "thickness_mm": -3}, {"kappa_c": 0.002}]}', "thickness_mm must be > 0"),
    ('{"layers": [{"name": "a", "kappa_c": 0.001, "kapa": 1}]}', "unknown keys"),
    ('{"layers": [{"kappa_c": 0.001}], "kappa_c_scaling": "cubic"}', "unknown kappa_c_scaling"),
    ('{"layers": [{"kappa_c": 0.001}], "kappa_c_scaling": "power"}', "kappa_c_scaling_power"),
    ('{"layers": [{"kappa_c": 0.001}], "kappa_c_reference_depth_mm": 0}', "reference_depth_mm must be > 0"),
])
def test_bad_tissue_files(tmp_path, content, needle_text):
    f = tmp_path / "bad.json"
    f.write_text(content)
    with pytest.raises(InputFileError) as exc:
        T.Tissue.from_file(f)
    msg = str(exc.value)
    assert msg.startswith(str(f)) and needle_text in msg and "\n" not in msg


def test_missing_tissue_and_unknown_preset(tmp_path):
    with pytest.raises(InputFileError, match="no such tissue file"):
        T.load_tissue(str(tmp_path / "none.json"))
    with pytest.raises(InputFileError, match="unknown tissue preset"):
        T.preset("liver")


# ------------------------------------------------------------------------------------------ CLI
def _trial_files(tmp_path, needle, theta0_deg, name="a"):
    """A synthetic trial from the simulator: recording, reference, image truth."""
    sim = sm.simulate_insertion(needle, sm.tissue_preset("soft"), L, sm.Insertion(theta0_rad=math.radians(theta0_deg)))
    ref = sm.default_reference_wavelengths(needle)
    w = fbg.wavelengths_for_curvatures(needle, sm.grating_curvatures(sim, needle), ref)
    rec, refp, truth = tmp_path / f"{name}.txt", tmp_path / "ref.txt", tmp_path / f"{name}_truth.csv"
    fbg.write_interrogator_log(rec, w[None])
    fbg.write_interrogator_log(refp, ref[None])
    evaluate.write_truth(truth, sm.image_truth(sim))
    return rec, refp, truth


def test_cli_fit_theta0(tmp_path, needle, capsys):
    npath = needle.save(tmp_path / "needle.json")
    a, ref, ta = _trial_files(tmp_path, needle, 1.0, "a")
    b, _, tb = _trial_files(tmp_path, needle, 1.6, "b")
    out = tmp_path / "fit"
    code = main(["fit-theta0", "--needle", str(npath), str(a), str(b), "--reference", str(ref), "--depth", "90",
                 "--truth", str(ta), str(tb), "--tissue", "soft-jig", "--fit-kappa-c", "-o", str(out)])
    assert code == 0
    text = capsys.readouterr().out
    assert "theta0: mean" in text
    d = json.loads((out / "theta0.json").read_text())
    got = [r["theta0_deg"] for r in d["trials"]]
    np.testing.assert_allclose(got, [1.0, 1.6], atol=0.1)
    assert d["theta0_deg"]["n"] == 2 and d["theta0_deg"]["mean"] == pytest.approx(np.mean(got))
    # a baseline's own theta0; its JSON has no NaN (strict JSON)
    assert main(["fit-theta0", "--needle", str(npath), str(a), "--reference", str(ref), "--depth", "90", "--truth", str(ta),
                 "--method", "interpolation", "-o", str(out)]) == 0
    d = json.loads((out / "theta0.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert d["trials"][0]["method"] == "interpolation" and d["trials"][0]["w_init_per_mm"] == [None] * 3


def test_cli_bad_input_is_one_line(tmp_path, needle, capsys):
    npath = needle.save(tmp_path / "needle.json")
    a, ref, ta = _trial_files(tmp_path, needle, 1.0)
    bad = tmp_path / "bad.json"
    bad.write_text('{"layers": [{"kappa_c": -1}]}')
    cases = [
        ["fit-theta0", "--needle", str(npath), str(a), "--reference", str(ref), "--depth", "90", "--truth", str(tmp_path / "no.csv")],
        ["fit-theta0", "--needle", str(npath), str(a), "--reference", str(ref), "--depth", "90", "--truth", str(ta), str(ta)],
        ["fit-theta0", "--needle", str(npath), str(a), "--reference", str(ref), "--depth", "90", "--truth", str(ta), "--tissue", str(bad)],
        ["sense", "--needle", str(npath), str(a), "--reference", str(ref), "--depth", "90", "--rotations", "sixty:180"],
        ["sense", "--needle", str(npath), str(a), "--reference", str(ref), "--depth", "90", "--tissue", "liver"],
    ]
    for argv in cases:
        code = _run(argv)
        err = capsys.readouterr().err.strip()
        assert code != 0, argv
        assert len(err.splitlines()) == 1 and "Traceback" not in err, err


def _run(argv):
    """Exit code of the CLI, whether it returns or exits (argparse errors exit)."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


def test_cli_sense_with_tissue_and_rotations(tmp_path, needle, capsys):
    npath = needle.save(tmp_path / "needle.json")
    a, ref, _ = _trial_files(tmp_path, needle, 1.0)
    pj = tmp_path / "p.json"
    assert main(["sense", "--needle", str(npath), str(a), "--reference", str(ref), "--depth", "90", "--tissue", "soft-hard-jig",
                 "--params-json", str(pj), "-o", str(tmp_path / "shape.csv"), "--method", "lie-group"]) == 0
    assert json.loads(pj.read_text())["kappa_c_per_mm"] == [0.0017, 0.0027]
    rot = tmp_path / "rot.txt"
    rot.write_text("60:180\n")
    assert main(["sense", "--needle", str(npath), str(a), "--reference", str(ref), "--depth", "90", "--rotations", str(rot),
                 "-o", str(tmp_path / "shape2.csv")]) == 0
    s, p = evaluate.read_shape(tmp_path / "shape2.csv")
    assert s[-1] == pytest.approx(90.0) and np.all(np.isfinite(p))
    assert main(["sense", "--needle", str(npath), str(a), "--reference", str(ref), "--depth", "90", "--tissue", "soft-jig",
                 "--method", "interpolation", "-o", str(tmp_path / "shape3.csv")]) == 0
    assert "bayesian and lie-group methods only" in capsys.readouterr().err


def test_errors_are_needleshape_errors():
    with pytest.raises(NeedleShapeError):
        T.layered_intrinsic(L, [50.0, 40.0])
    with pytest.raises(NeedleShapeError):
        T.estimate_layered(None, None, L, boundaries_mm=[45.0], kappa_c_ref=[0.001])
    with pytest.raises(NeedleShapeError):
        T.fit_theta0(lambda th: None, np.zeros((3, 2)), bound_deg=0.0)


def test_sense_rotations_writes_the_insertion_frame(tmp_path):
    # sense --rotations must give the same insertion-frame shape as estimate_in_tissue
    import numpy as np

    from needleshape import fbg, tissue
    from needleshape.cli import main
    from needleshape.cli.sense import default_example
    from needleshape.needle import Needle

    needle_path, rec, ref = default_example()
    out = tmp_path / "s.csv"
    # the example was recorded without a rotation, so the fit need not converge (exit 3, shape still written)
    assert main(["sense", "--needle", needle_path, rec, "--reference", ref, "--depth", "90", "--rotations", "60:180",
                 "-o", str(out), "--method", "lie-group"]) in (0, 3)
    needle = Needle.from_file(needle_path)
    kappa = fbg.curvatures(needle, fbg.read_recording(rec, 3, 3).mean(), fbg.read_recording(ref, 3, 3).mean())
    expected = tissue.estimate_in_tissue(needle, kappa, 90.0, rotations=tissue.parse_rotations("60:180"))
    got = np.loadtxt(out, delimiter=",", skiprows=1)
    np.testing.assert_allclose(got[-1, 1:], expected.tip_mm, atol=2e-6)
