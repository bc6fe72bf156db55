"""Random malformed inputs to the CLI: one line `bopomdp: error: ...`, exit 2, no traceback.

Each strategy builds input that is wrong by construction (a wrong-typed or out-of-range
config value, a height map with a NaN or the wrong shape, random bytes as a mesh, a
non-number in a resume log), so every example must be refused.
"""

from __future__ import annotations

import csv
import io
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flight.cli import main

SETTINGS = settings(max_examples=25, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])
FLY = ["fly", "--link", "kinematic", "--steps", "1", "--quiet", "--rerun", "off"]


def _refused(capsys, argv) -> None:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("bopomdp: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err


def _not_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return True
    return False


# --- config TOML --------------------------------------------------------------------------------
BAD_VALUES = {
    "steps": st.one_of(st.integers(max_value=0), st.text(max_size=5), st.floats()),
    "altitude": st.one_of(st.text(max_size=5), st.floats(max_value=0.5),
                          st.sampled_from([float("nan"), float("inf")])),
    "planner": st.text(max_size=8).filter(lambda s: s not in
                                          ("random", "explorer", "myopic", "sbo", "bopomdp")),
    "lengthscale": st.floats(max_value=0.0),
    "kernel": st.text(max_size=8).filter(lambda s: s not in
                                         ("rbf", "matern32", "matern52", "exponential")),
    "grid": st.integers(max_value=1),
    "speed": st.floats(max_value=0.0499),  # 1e-6 m/s once grew to 7.8 GB and died
    "max_turn_deg": st.one_of(st.floats(max_value=0.0), st.floats(min_value=150.001),
                              st.text(max_size=5)),
    # Past the default max_turn_deg (60) too: the discrete set cannot outreach the span.
    "discrete_turn_deg": st.one_of(st.floats(max_value=0.0), st.floats(60.001, 150.0),
                                   st.text(max_size=5)),
    "widen_k": st.one_of(st.floats(max_value=0.0), st.text(max_size=5),
                         st.sampled_from([float("nan"), float("inf")])),
    "unknown_key": st.integers(),
}


def _toml_value(v) -> str:
    if isinstance(v, str):
        return '"' + v.encode("unicode_escape").decode().replace('"', '\\"') + '"'
    if isinstance(v, float):
        return "nan" if v != v else ("inf" if v == float("inf") else
                                     "-inf" if v == float("-inf") else repr(v))
    return repr(v)


@SETTINGS
@given(key=st.sampled_from(sorted(BAD_VALUES)), data=st.data(),
       garbage=st.sampled_from(["", "", "x = = 1\n", "[table\n", "steps = 1\nsteps = 2\n"]))
def test_malformed_config_toml(tmp_path, capsys, key, data, garbage):
    value = data.draw(BAD_VALUES[key])
    path = tmp_path / "bad.toml"
    path.write_text(garbage + f"{key} = {_toml_value(value)}\n")
    # No --steps flag here: it would override the file's bad steps.
    argv = [a for a in FLY if a not in ("--steps", "1")]
    _refused(capsys, [*argv, "--config", str(path), "--out", str(tmp_path / "o")])


# --- height maps --------------------------------------------------------------------------------
@st.composite
def bad_height_maps(draw):
    kind = draw(st.sampled_from(["nan", "shape", "tiny", "bytes", "dtype"]))
    if kind == "bytes":
        return draw(st.binary(max_size=200))
    if kind == "shape":
        dims = draw(st.sampled_from([(5,), (3, 3, 3), ()]))
        arr = np.zeros(dims)
    elif kind == "tiny":
        arr = np.zeros(draw(st.sampled_from([(1, 5), (5, 1), (0, 4), (1, 1)])))
    elif kind == "dtype":
        arr = np.array([["a", "b"], ["c", "d"]])
    else:
        n = draw(st.integers(2, 8))
        arr = np.asarray(draw(st.lists(st.floats(-2, 2), min_size=n * n, max_size=n * n)),
                         dtype=float).reshape(n, n)
        i, j = draw(st.integers(0, n - 1)), draw(st.integers(0, n - 1))
        arr[i, j] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


@SETTINGS
@given(blob=bad_height_maps())
def test_malformed_height_map(tmp_path, capsys, blob):
    path = tmp_path / "map.npy"
    path.write_bytes(blob)
    _refused(capsys, [*FLY, "--terrain", str(path), "--terrain-size", "4x4",
                      "--out", str(tmp_path / "o")])


# --- meshes -------------------------------------------------------------------------------------
@SETTINGS
@given(ext=st.sampled_from(["stl", "obj", "ply"]),
       blob=st.one_of(st.binary(max_size=300),
                      st.text(alphabet="vf 0123456789.-\n", max_size=80).map(str.encode)))
def test_malformed_mesh(tmp_path, capsys, ext, blob):
    # Random bytes, or an OBJ-like scramble of v/f lines: never a closed terrain surface
    # (some scrambles parse into a handful of faces; those must still be refused, e.g. as
    # degenerate or below-altitude terrain, never with a traceback).
    path = tmp_path / f"mesh.{ext}"
    path.write_bytes(blob)
    capsys.readouterr()
    status = main([*FLY, "--terrain", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if status != 0:
        assert status == 2 and err.startswith("bopomdp: error: ") and err.count("\n") == 1


# --- resume logs --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def good_run():
    d = Path(tempfile.mkdtemp(prefix="good-run-"))
    assert main([*FLY, "--steps", "2", "--out", str(d / "run")]) == 0
    yield d / "run"
    shutil.rmtree(d, ignore_errors=True)


NUMERIC = {"observations.csv": ("step", "t", "x", "y", "z", "range_m", "valid", "accepted"),
           "steps.csv": ("step", "decision", "end_x", "end_y", "end_heading", "reward",
                         "planning_time_s")}


@SETTINGS
@given(name=st.sampled_from(sorted(NUMERIC)), data=st.data(),
       how=st.sampled_from(["cell", "fields", "header", "garbage", "empty"]))
def test_malformed_resume_logs(tmp_path, capsys, good_run, name, data, how):
    run = Path(tempfile.mkdtemp(dir=tmp_path)) / "run"  # one per example
    shutil.copytree(good_run, run)
    path = run / name
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    if how == "cell":
        col = rows[0].index(data.draw(st.sampled_from(NUMERIC[name])))
        r = data.draw(st.integers(1, len(rows) - 1))
        rows[r][col] = data.draw(st.text(max_size=6).filter(_not_float))
    elif how == "fields":
        r = data.draw(st.integers(1, len(rows) - 1))
        rows[r] = rows[r][:data.draw(st.integers(0, len(rows[r]) - 1))]
    elif how == "header":
        rows[0][data.draw(st.integers(0, len(rows[0]) - 1))] = data.draw(
            st.text(min_size=1, max_size=5).filter(lambda s: s not in rows[0]))
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    text = buf.getvalue()
    if how == "garbage":
        text = data.draw(st.text(max_size=100))
    elif how == "empty":
        text = ""
    path.write_text(text)
    capsys.readouterr()
    status = main(["fly", "--resume", str(run), "--quiet", "--rerun", "off"])
    err = capsys.readouterr().err
    assert status == 2, err
    assert err.startswith("bopomdp: error: ") and err.count("\n") == 1


@SETTINGS
@given(text=st.one_of(st.text(max_size=60),
                      st.just('{"config": {"steps": -1}, "link": "twin", "faults": []}'),
                      st.just('{"config": {}, "link": "twin", "faults": ["gremlins"]}'),
                      st.just('{"config": {}, "link": "boat", "faults": []}')))
def test_malformed_run_json(tmp_path, capsys, good_run, text):
    run = Path(tempfile.mkdtemp(dir=tmp_path)) / "run"  # one per example
    shutil.copytree(good_run, run)
    (run / "run.json").write_text(text)
    _refused(capsys, ["fly", "--resume", str(run), "--quiet", "--rerun", "off"])


@SETTINGS
@given(text=st.text(max_size=40))
def test_malformed_fault_flags(tmp_path, capsys, text):
    from twin.faults import FaultError, parse_fault

    try:
        parse_fault(text)
    except FaultError:
        _refused(capsys, ["fly", "--fault", text, "--steps", "1", "--quiet", "--rerun", "off",
                          "--out", str(tmp_path / "o")])
        return
    # A well-formed fault on the kinematic link is refused too (faults need the twin).
    _refused(capsys, [*FLY, "--fault", text, "--out", str(tmp_path / "o")])


# --- absurd sizes and places ----------------------------------------------------------------------
def test_a_complex_height_map_is_refused(tmp_path, capsys):
    path = tmp_path / "map.npy"
    np.save(path, np.ones((20, 20)) * (1 + 2j))
    _refused(capsys, [*FLY, "--terrain", str(path), "--terrain-size", "4x4"])
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("size", ["100000x100000", "600x600"])
def test_an_area_too_large_for_memory_is_one_line_not_a_memory_error(tmp_path, capsys, size):
    # 600 m at 0.1 m is 36 million nodes (MAX_TERRAIN_NODES is 25 million); 100 km asks
    # for terabytes. Both must be refused before anything is allocated.
    capsys.readouterr()
    assert main([*FLY, "--terrain", "hills", "--terrain-size", size, "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "smaller area" in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("start", ["[1000.0, 0.0, 0.0]", "[0.0, -5.5, 1.0]"])
def test_a_start_off_the_map_is_refused(tmp_path, capsys, start):
    (tmp_path / "m.toml").write_text(f"start = {start}\n")  # two_pits spans -5..5 m
    _refused(capsys, [*FLY, "--terrain", "two_pits", "--config", str(tmp_path / "m.toml"),
                      "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def test_an_altitude_beyond_the_rangefinders_range_is_refused(tmp_path, capsys):
    # The twin's laser reads up to 10 m (twin/rangefinder.py); at 60 m every reading of a
    # flight once came back invalid, and the flight "completed" without a word.
    (tmp_path / "m.toml").write_text("altitude = 60.0\n")
    _refused(capsys, ["fly", "--link", "twin", "--steps", "1", "--quiet", "--rerun", "off",
                      "--config", str(tmp_path / "m.toml"), "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def test_a_mesh_with_a_nan_vertex_is_refused(tmp_path, capsys):
    import trimesh

    vertices = np.array([[0, 0, 0], [4, 0, 0], [0, 4, 0], [4, 4, np.nan]], float)
    path = tmp_path / "nan.stl"
    trimesh.Trimesh(vertices, [[0, 1, 2], [1, 3, 2]], process=False).export(path)
    _refused(capsys, [*FLY, "--terrain", str(path), "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def test_a_sitl_start_off_the_map_is_refused(capsys):
    _refused(capsys, ["sitl", "--terrain", "hills", "--start", "500,500", "--duration", "1"])
