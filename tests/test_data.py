"""Measurement files in (CSV, NPZ) and estimates out: formats, validation, atomic writes."""

import os

import numpy as np
import pytest

from jaxobs._validation import JaxobsError
from jaxobs.data import read_measurements, uniform_step, write_estimates
from jaxobs.systems import two_link_arm


def write(tmp_path, text, name="y.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_csv_outputs_inputs_and_comments(tmp_path):
    path = write(tmp_path, "# recorded by hand\nt,q1,q2,u1\n0,1,2,0.5\n0.1,1.5,2.5,0.25\n")
    d = read_measurements(path)
    np.testing.assert_array_equal(d.t, [0.0, 0.1])
    np.testing.assert_array_equal(d.y, [[[1, 2], [1.5, 2.5]]])
    np.testing.assert_array_equal(d.u, [[0.5], [0.25]])
    assert d.output_names == ("q1", "q2") and d.input_names == ("u1",)


def test_npz_single_and_many_series(tmp_path):
    t = np.arange(4) * 0.5
    np.savez(tmp_path / "a.npz", t=t, y=np.ones((4, 2)))
    np.savez(tmp_path / "b.npz", t=t, y=np.ones((3, 4, 2)), u=np.zeros((4, 0)))
    assert read_measurements(tmp_path / "a.npz").y.shape == (1, 4, 2)
    b = read_measurements(tmp_path / "b.npz", two_link_arm())
    assert b.y.shape == (3, 4, 2) and b.u is None


@pytest.mark.parametrize("text, message", [
    ("", "the file is empty"),
    ("# only a comment\n", "the file is empty"),
    ("time,y1\n0,1\n", "no column 't' in the header time,y1"),
    ("t,y1\n", "a header and no data rows"),
    ("t,y1,y2\n0,1,2\n0.1,abc,2\n", "line 3, column 'y1': expected a number, got 'abc'"),
    ("t,y1,u1\n0,1,2\n0.1,1,\n", "line 3, column 'u1': expected a number, got ''"),
    ("t,y1,y2\n0,1\n", "line 2 has 2 cells, the header has 3"),
    ("t,y1,y1\n0,1,2\n0.1,1,2\n", "column 'y1' appears twice"),
    ("t,y1,y2\n0,1,2\n", "at least 2 samples"),
    ("t,y1,y2\n0,1,nan\n0.1,1,\n", "output 'y2' is missing \\(NaN\\) at every sample"),
    ("t,y1,y2\n0,1,inf\n0.1,1,2\n", "output 'y2' is inf at t = 0, expected a number or NaN"),
    ("t,y1,y2\n0,1,2\nnan,1,2\n", "t at sample 1 is not a finite number"),
    ("t,u1\n0,1\n0.1,2\n", "no output column in the header t,u1"),
    ("t,y1\n0,1\n0.1,2\n", "the system has 2 output\\(s\\), the file has 1 \\(y1\\)"),
])
def test_csv_errors_name_file_and_column(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(JaxobsError, match=f"^--data '{path}': .*{message}"):
        read_measurements(path, two_link_arm())


def test_missing_outputs_are_nan(tmp_path):
    """An empty or nan output cell is a missing sample of that output (CSV); NaN in an NPZ's y
    too, checked per series."""
    path = write(tmp_path, "t,y1,y2\n0,1,\n0.1,nan,2\n0.2,NaN,3\n")
    d = read_measurements(path, missing=True)
    np.testing.assert_array_equal(d.y, [[[1, np.nan], [np.nan, 2], [np.nan, 3]]])
    with pytest.raises(JaxobsError, match="output 'y2' is missing \\(empty or nan\\) at t = 0; "
                                          "every sample needs every output here"):
        read_measurements(path)  # unless asked for (jaxobs fit needs every sample)
    y = np.ones((2, 3, 1))
    y[0, 1] = np.nan
    np.savez(tmp_path / "a.npz", t=np.arange(3.0), y=y)
    assert np.isnan(read_measurements(tmp_path / "a.npz", missing=True).y).sum() == 1
    y[1] = np.nan
    np.savez(tmp_path / "a.npz", t=np.arange(3.0), y=y)
    with pytest.raises(JaxobsError, match="output 'y1' of series 1 is missing \\(NaN\\) at every"):
        read_measurements(tmp_path / "a.npz", missing=True)
    np.savez(tmp_path / "a.npz", t=np.arange(3.0), y=np.ones((3, 1)), u=[0, np.nan, 1])
    with pytest.raises(JaxobsError, match="u at sample 1 is not a finite number"):
        read_measurements(tmp_path / "a.npz")


def test_npz_and_extension_errors(tmp_path):
    np.savez(tmp_path / "noy.npz", t=np.arange(3.0))
    with pytest.raises(JaxobsError, match="no array 'y' \\(found: t\\)"):
        read_measurements(tmp_path / "noy.npz")
    np.savez(tmp_path / "short.npz", t=np.arange(3.0), y=np.ones((2, 2)))
    with pytest.raises(JaxobsError, match="array 'y' expected shape \\(3, p\\)"):
        read_measurements(tmp_path / "short.npz")
    with pytest.raises(JaxobsError, match="expected a .csv or .npz file, got '.txt'"):
        read_measurements(write(tmp_path, "t\n", "y.txt"))
    with pytest.raises(JaxobsError, match="no such file"):
        read_measurements(tmp_path / "absent.csv")


def test_uniform_step():
    assert uniform_step([1.0, 1.1, 1.2, 1.3]) == pytest.approx(0.1)
    with pytest.raises(JaxobsError, match=r"t must increase, but t\[2\] = 0.1 follows t\[1\]"):
        uniform_step([0.0, 0.2, 0.1])
    with pytest.raises(JaxobsError, match=r"not uniform \(step 0.3 from t\[1\] = 0.1.*ekf needs"):
        uniform_step([0.0, 0.1, 0.4, 0.5], needs="ekf")


@pytest.mark.parametrize("ext", [".csv", ".npz"])
def test_estimates_round_trip_with_header(tmp_path, ext):
    t, x = np.array([0.0, 0.1, 0.2]), np.random.default_rng(0).normal(size=(3, 2))
    path = write_estimates(tmp_path / f"x{ext}", t, x, ("angle", "rate"))
    if ext == ".csv":
        lines = path.read_text().splitlines()
        assert lines[0] == "t,angle,rate"
        back = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])
        np.testing.assert_array_equal(back, np.column_stack([t, x]))  # repr round-trips
    else:
        z = np.load(path)
        np.testing.assert_array_equal(z["x_hat"], x)
        assert list(z["state_names"]) == ["angle", "rate"]
    umask = os.umask(0)
    os.umask(umask)
    assert (path.stat().st_mode & 0o777) == 0o666 & ~umask


def test_estimates_written_whole_or_not_at_all(tmp_path, monkeypatch):
    path = write(tmp_path, "old contents\n", "x.csv")

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_estimates(path, [0.0], np.zeros((1, 2)), ("a", "b"))
    assert path.read_text() == "old contents\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.csv"]  # no temporary left
    with pytest.raises(JaxobsError, match="a CSV holds one series, the data has 2"):
        write_estimates(path, [0.0], np.zeros((2, 1, 2)), ("a", "b"))
