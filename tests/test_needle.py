import json

import numpy as np
import pytest

from needleshape.errors import NeedleFileError
from needleshape.needle import Needle, example_needle, paper_calibration_matrices


def all_needle_files(shared_data):
    return sorted(shared_data.rglob("*.json"))


def test_every_real_file_loads_and_round_trips(shared_data):
    files = all_needle_files(shared_data)
    assert len(files) == 7
    for f in files:
        n = Needle.from_file(f)
        original = json.loads(f.read_text())
        # the lab's format back, key for key (and in the same key order)
        assert n.to_jhu_dict() == original, f
        assert list(n.to_jhu_dict()) == list(original)
        # our own format and back, losslessly
        own = Needle.from_dict(json.loads(json.dumps(n.to_dict())))
        assert own.to_jhu_dict() == original
        np.testing.assert_array_equal(own.calibration, n.calibration)
        np.testing.assert_array_equal(own.aa_from_tip_mm, n.aa_from_tip_mm)


def test_locations_are_measured_from_the_base(needle_0004):
    # Sensor Locations 65, 100, 135, 155 mm from the base of a 165 mm needle
    np.testing.assert_allclose(needle_0004.aa_from_tip_mm, [100, 65, 30, 10])
    assert needle_0004.inserted(40.0).tolist() == [False, False, True, True]
    np.testing.assert_allclose(needle_0004.aa_s_mm(90.0), [-10, 25, 60, 80])


def test_stiffness_matches_issue_values(needle_0004):
    ei, ei2, gj = needle_0004.stiffness
    assert ei == pytest.approx(25539.640407, abs=1e-6)
    assert ei2 == ei
    assert gj == pytest.approx(19798.170858, abs=1e-6)


def test_location_keys_of_both_spellings(jig_dir):
    a = Needle.from_file(jig_dir / "needle_params_3CH-4AA-0002.json")  # keys "99"
    b = Needle.from_file(jig_dir / "needle_params_3CH-4AA-0002_older-version.json")  # keys "99.0"
    np.testing.assert_array_equal(a.aa_from_tip_mm, b.aa_from_tip_mm)
    # the older version's second row has the opposite sign: visible, not silently merged
    np.testing.assert_allclose(a.calibration[:, 0], b.calibration[:, 0])
    np.testing.assert_allclose(a.calibration[:, 1], -b.calibration[:, 1])
    assert any("material" in s for s in a.assumptions)
    assert a.weights is None and any("weights are 0" in s for s in a.assumptions)


def test_weights_and_multicore(shared_data):
    w = Needle.from_file(shared_data / "needles" / "needle_params_2022-10-10_Jig-Calibration_all_weights.json")
    assert w.n_channels == 2 and w.calibration.shape == (4, 2, 2)
    # the lab's weights (summing to 1 in this file) are read in the lab's convention, (w / sum w)^2
    lab = np.array([0.396476763225053, 0.377702305364081, 0.097712380157397, 0.12810855125347])
    np.testing.assert_allclose(w.weights, (lab / lab.sum()) ** 2, rtol=1e-12)
    mcf = Needle.from_file(shared_data / "needles" /
                           "needle_params_7CH-4AA-0001-MCF-even_2023-03-29_Jig-Calibration_clinically-relevant-2_weighted.json")
    assert mcf.central_core_channel == 4 and mcf.n_cal == 3
    bare = Needle.from_file(shared_data / "needles" / "needle_params_MCF-4CH-4AA-0001.json")
    assert not bare.calibrated


def test_example_needle_is_the_papers():
    n = example_needle()
    np.testing.assert_allclose(n.aa_from_tip_mm, [70, 26, 11])
    c = paper_calibration_matrices()
    for a in range(3):
        # the stored matrices are the pseudo-inverses of the paper's C_i
        np.testing.assert_allclose(n.calibration[a] @ c[a], np.eye(2), atol=1e-9)


def test_save_refuses_to_overwrite_its_source(tmp_path, needle_0004):
    src = tmp_path / "n.json"
    needle_0004.save(src, format="jhu")
    n = Needle.from_file(src)
    before = src.read_text()
    with pytest.raises(Exception, match="overwrite"):
        n.save(src)
    assert src.read_text() == before


@pytest.mark.parametrize("text, message", [
    ("", "not valid JSON"),
    ('{"length": 165', "not valid JSON"),
    ("[1, 2]", "JSON object"),
    ('{"length": 165, "# channels": 3}', "Sensor Locations"),
    ('{"length": 165, "# channels": 3, "Sensor Locations": {"1": 65}, "Calibration Matrices": {"65": [[1, 2], [3, 4]]}}', "2 x 3"),
    ('{"length": 165, "# channels": 3, "Sensor Locations": {"1": 65}, "Calibration Matrices": {"70": [[1, 2, 3], [3, 4, 5]]}}', "no entry for sensor location"),
    ('{"length": -1, "# channels": 3, "Sensor Locations": {"1": 65}}', "length"),
    ('{"length": 165, "# channels": 3, "Sensor Locations": {"1": 200}}', "outside the needle"),
    ('{"length": 165, "# channels": 3, "Sensor Locations": {"1": 65}, "Calibration Matrices": {"65": [[1, NaN, 3], [3, 4, 5]]}}', "NaN"),
])
def test_malformed_files_raise_clear_errors(tmp_path, text, message):
    f = tmp_path / "bad.json"
    f.write_text(text)
    with pytest.raises(NeedleFileError, match=message) as info:
        Needle.from_file(f)
    assert str(f) in str(info.value) and "\n" not in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(NeedleFileError, match="no such needle file"):
        Needle.from_file(tmp_path / "nope.json")
