"""Benchmark result files: `camera/<ts>.jpg qw qx qy qz tx ty tz`, atomic, read back with line numbers."""

from __future__ import annotations

import numpy as np
import pytest

from nightloc.runtime.core.errors import FormatError
from nightloc.runtime.core.pose import Pose
from nightloc.runtime.core.results import read_results, write_results
from nightloc.runtime.readers.robotcar import submission_name

SPEC = (
    "rear/1417178853389469.jpg 0.655230866337965 -0.536609290501044 -0.340346549997501 "
    "-0.408516459863989 24.0944 24.8552 -120.244"
)


def test_spec_example_round_trip(tmp_path):
    p = tmp_path / "in.txt"
    p.write_text(SPEC + "\n")
    res = read_results(p)
    pose = res["rear/1417178853389469.jpg"]
    np.testing.assert_allclose(pose.t, [24.0944, 24.8552, -120.244])
    np.testing.assert_allclose(np.linalg.norm(pose.q), 1.0)
    out = tmp_path / "out.txt"
    assert write_results(out, res) == 1
    line = out.read_text().splitlines()[0].split()
    assert line[0] == "rear/1417178853389469.jpg" and len(line) == 8
    spec = np.array([float(x) for x in SPEC.split()[1:]])
    spec[:4] /= np.linalg.norm(spec[:4])  # the example's quaternion is unit to 6 digits; poses normalise
    np.testing.assert_allclose([float(x) for x in line[1:]], spec, atol=1e-12)


def test_names_written_as_given_and_t_not_centre(tmp_path):
    pose = Pose.from_center([1, 0, 0, 0], [1, 2, 3])
    out = tmp_path / "r.txt"
    names = [submission_name("night/rear/1418235223450115.jpg"), "IMG_20140520_182846.jpg"]
    write_results(out, [(n, pose) for n in names])
    lines = out.read_text().splitlines()
    expect = ["rear/1418235223450115.jpg", "1.0", "0.0", "0.0", "0.0", "-1.0", "-2.0", "-3.0"]
    assert lines[0].split() == expect
    assert lines[1].split()[0] == "IMG_20140520_182846.jpg"  # other layouts keep their names
    np.testing.assert_allclose(read_results(out)["rear/1418235223450115.jpg"].center, [1, 2, 3])


def test_robotcar_submission_name_refuses_other_layouts():
    assert submission_name("dawn/left/1.jpg") == "left/1.jpg"
    for bad in ("a.jpg", "x/y/z/w.jpg", "night/front/1.jpg"):
        with pytest.raises(FormatError, match="not a RobotCar Seasons name"):
            submission_name(bad)


def test_bad_results_write_nothing(tmp_path):
    out = tmp_path / "r.txt"
    p = Pose([1, 0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="twice"):
        write_results(out, [("rear/1.jpg", p), ("rear/1.jpg", p)])
    with pytest.raises(ValueError, match="whitespace"):
        write_results(out, {"rear/a b.jpg": p})
    with pytest.raises(ValueError, match="not a Pose"):
        write_results(out, {"rear/1.jpg": [1, 0, 0, 0, 0, 0, 0]})
    assert list(tmp_path.iterdir()) == []
    out.write_text("old\n")
    with pytest.raises(ValueError):
        write_results(out, [("rear/1.jpg", p), ("rear/1.jpg", p)])
    assert out.read_text() == "old\n"


@pytest.mark.parametrize(
    "text,line,problem",
    [
        ("rear/1.jpg 1 0 0 0 0 0\n", 1, "got 7 tokens"),
        ("\nrear/1.jpg 1 0 0 0 0 0 zero\n", 2, "bad number"),
        ("rear/1.jpg 1 0 0 0 0 0 nan\n", 1, "non-finite"),
        ("rear/1.jpg 0 0 0 0 0 0 0\n", 1, "quaternion is zero"),
        ("rear/0.jpg 1 0 0 0 0 0 0\nrear/1.jpg 2 0 0 0 0 0 0\n", 2, "has norm 2, not 1"),
        ("rear/1.jpg 1 0 0 0 0 0 0\nrear/1.jpg 1 0 0 0 0 0 0\n", 2, "appears twice (first on line 1)"),
    ],
)
def test_read_errors_name_file_and_line(tmp_path, text, line, problem):
    p = tmp_path / "r.txt"
    p.write_text(text)
    with pytest.raises(FormatError) as e:
        read_results(p)
    assert str(e.value).startswith(f"{p}:{line}:") and problem in str(e.value)


def test_empty_and_missing(tmp_path):
    p = tmp_path / "r.txt"
    p.write_text("")
    assert read_results(p) == {}
    with pytest.raises(FormatError, match="not found"):
        read_results(tmp_path / "none.txt")


def test_byte_order_mark_before_the_first_name(tmp_path):
    p = tmp_path / "bom.txt"
    p.write_bytes(b"\xef\xbb\xbf" + (SPEC + "\n").encode())
    assert list(read_results(p)) == ["rear/1417178853389469.jpg"]
