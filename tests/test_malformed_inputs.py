"""Random malformed inputs to the CLI: one line `bopomdp: error: ...`, exit 2, no traceback.

Each strategy builds input that is wrong by construction (a wrong-typed or out-of-range
config value, a height map with a NaN or the wrong shape, random bytes as a mesh, a
non-number in a resume log), so every example must be refused.
"""

from __future__ import annotations

import csv
import io
import os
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


def _refused(capsys, argv) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("bopomdp: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    return err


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
    # An integer in [1, 61] (the acquisition grid): none below, above, fractional or text.
    "widen_batch": st.one_of(st.integers(max_value=0), st.integers(min_value=62),
                             st.floats(1.01, 60.99).filter(lambda v: v != int(v)),
                             st.text(max_size=5)),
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


@pytest.mark.parametrize(("name", "text", "says"), [
    ("noy.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n"
     "0\n1\n2\n", "not a well-formed PLY file (no 'y' in it)"),  # was "'y'"
    ("two.stl", "solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n"
     "endloop\nendfacet\nendsolid\n", "not a well-formed STL file (cannot reshape"),
    ("flat.obj", "v 0 0\nv 1 0\nv 0 1\nf 1 2 3\n",  # trimesh's "Triangles must be (n, 3, 3)!"
     "has vertices without three coordinates"),
    ("folder.stl", None, "is a folder, not a file"),  # "does not exist"
])
def test_a_malformed_mesh_is_refused_in_our_words(tmp_path, capsys, name, text, says):
    path = tmp_path / name
    if text is None:
        path.mkdir()
    else:
        path.write_text(text)
    err = _refused(capsys, [*FLY, "--terrain", str(path), "--out", str(tmp_path / "o")])
    assert says in err and str(path) in err


@pytest.mark.parametrize("make", [lambda p: p.symlink_to("/dev/zero"), os.mkfifo],
                         ids=["device", "fifo"])
def test_a_terrain_file_that_is_no_regular_file_is_named_so(tmp_path, capsys, make):
    # It said "does not exist" of a file that does (and it is never read: it may not end).
    path = tmp_path / "map.npy"
    make(path)
    err = _refused(capsys, [*FLY, "--terrain", str(path), "--terrain-size", "10x10",
                            "--out", str(tmp_path / "o")])
    assert f"terrain file {path} is not a regular file" in err


def test_a_terrain_size_for_a_mesh_is_refused_not_ignored(tmp_path, capsys):
    # A 6 x 6 m box flown with --terrain-size 50x50: run.json recorded 50 x 50, the flight
    # was over the mesh's own 6 x 6 m.
    import trimesh

    path = tmp_path / "box.stl"
    trimesh.creation.box(extents=(6, 6, 0.5)).export(path)
    err = _refused(capsys, [*FLY, "--terrain", str(path), "--terrain-size", "50x50",
                            "--out", str(tmp_path / "o")])
    assert "has its own footprint" in err
    assert main([*FLY, "--terrain", str(path), "--out", str(tmp_path / "o")]) == 0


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


@pytest.mark.parametrize("how", ["missing", "empty"])
def test_a_resume_without_the_readings_of_its_steps_is_refused(tmp_path, capsys, good_run,
                                                               how):
    # Resumed, it warned that the replay differed, then rewrote summary.json from a belief
    # of no readings ("observations": 0): the finished flight's result was replaced.
    run = tmp_path / "run"
    shutil.copytree(good_run, run)
    summary = (run / "summary.json").read_bytes()
    if how == "missing":
        (run / "observations.csv").unlink()
    else:
        (run / "observations.csv").write_text("")
    err = _refused(capsys, ["fly", "--resume", str(run), "--quiet", "--rerun", "off"])
    assert "observations.csv is missing or empty" in err
    assert (run / "summary.json").read_bytes() == summary


@pytest.fixture(scope="module")
def good_experiment():
    d = Path(tempfile.mkdtemp(prefix="good-experiment-"))
    assert main(["experiment", "--trials", "1", "--steps", "2", "--planners", "random",
                 "--workers", "1", "--quiet", "--out", str(d / "exp")]) == 0
    yield d / "exp"
    shutil.rmtree(d, ignore_errors=True)


@pytest.mark.parametrize(("command", "name"), [
    ("fly", "summary.json"), ("fly", "belief.png"),  # written over at the end of a resume
    ("experiment", "results/trials.jsonl"), ("experiment", "summary.json"),
    ("experiment", "config.json")])
def test_a_folder_in_a_files_place_is_named_in_words(tmp_path, capsys, good_run,
                                                     good_experiment, command, name):
    # Each was Python's own "[Errno 21] Is a directory: '.summary.json.tmp' -> ...", and
    # the rename's temporary file was left behind.
    run = tmp_path / "run"
    shutil.copytree(good_run if command == "fly" else good_experiment, run)
    (run / name).unlink()
    (run / name).mkdir()
    extra = ["--rerun", "off"] if command == "fly" else ["--workers", "1"]
    err = _refused(capsys, [command, "--resume", str(run), "--quiet", *extra])
    assert "Errno" not in err
    assert (f"{run / name} is a folder, not a file" in err
            or err.endswith(f"unreadable {name}: Is a directory\n")), err
    assert not list(run.rglob(".*.tmp"))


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


# --- absurd magnitudes ----------------------------------------------------------------------------
@pytest.mark.parametrize("line", [
    "noise_std = 1e200",  # its square overflowed: an OverflowError traceback
    "kappa = 1e308", "kernel_variance = 1e308", "lengthscale = 1e308", "lengthscale = 1e-308",
    "noise_var = 1e308", "prior_mean = -1e308", "altitude = 1e308", "margin = 1e308",
    "variance_bounds = [1e-308, 1e308]", "lengthscale_bounds = [1e-308, 1e308]",
])
def test_a_magnitude_past_its_limit_is_one_line(tmp_path, capsys, line):
    # With fixed hyper-parameters nothing else bounds them: these flew with RuntimeWarnings
    # and infinite rewards, or died in a traceback (flight.limits: lengths, variances, kappa).
    (tmp_path / "m.toml").write_text(line + "\n")
    err = _refused(capsys, [*FLY, "--hyper", "fixed", "--config", str(tmp_path / "m.toml"),
                            "--out", str(tmp_path / "o")])
    assert "(flight.limits)" in err and line.split()[0] in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(("line", "says"), [
    # Each flew, exit 0, before: widening capped only by the iterations, a refit never
    # coming, five identical straight splines, a seed JSON readers cannot hold exactly.
    ("widen_k = 1e308", "at most 61 (the acquisition grid's points"),
    ("refit_every = 1e18", "at most 8,192 (flight.limits)"),
    ("discrete_turn_deg = 1e-300", "from 1 to 150 (flight.limits)"),
    ("max_turn_deg = 0.5", "from 1 to 150 (flight.limits)"),
    ("seed = 1e30", "at most 9,007,199,254,740,991 (flight.limits)"),
    ("seed = 9007199254740992", "at most 9,007,199,254,740,991 (flight.limits)"),
])
def test_an_absurd_planner_or_seed_value_is_one_line(tmp_path, capsys, line, says):
    (tmp_path / "m.toml").write_text(line + "\n")
    err = _refused(capsys, [*FLY, "--config", str(tmp_path / "m.toml"),
                            "--out", str(tmp_path / "o")])
    assert line.split()[0] in err and says in err, err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv", [["experiment", "--seed", "9007199254740992"],
                                  ["sitl", "--duration", "1", "--seed", "9007199254740992"]])
def test_a_seed_past_what_json_holds_is_refused_everywhere(tmp_path, capsys, argv):
    assert "at most 9,007,199,254,740,991" in _refused(capsys, [*argv, "--out",
                                                                str(tmp_path / "o")]
                                                        if argv[0] != "sitl" else argv)


def test_the_largest_planner_values_and_seed_still_fly(tmp_path, capsys):
    (tmp_path / "m.toml").write_text("widen_k = 61\nrefit_every = 8192\nmax_turn_deg = 1\n"
                                     "seed = 9007199254740991\n")
    assert main([*FLY, "--config", str(tmp_path / "m.toml"), "--out", str(tmp_path / "o")]) == 0


def test_terrain_heights_past_their_limit_are_one_line(tmp_path, capsys):
    path = tmp_path / "deep.npy"
    np.save(path, np.full((5, 5), -1e308))  # a flat map: every check before the GP passed
    mesh = tmp_path / "tall.obj"
    mesh.write_text("v 0 0 0\nv 4 0 0\nv 0 4 1e300\nf 1 2 3\n")
    # (Refused before too, but after the GP's RuntimeWarnings: now named at the terrain.)
    for argv in (["--terrain", str(path), "--terrain-size", "4x4"],
                 ["--terrain-scale", "1e308"],  # hills times 1e308 overflowed
                 ["--terrain", str(mesh)]):
        assert "(flight.limits)" in _refused(capsys, [*FLY, *argv, "--out",
                                                       str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("ext", ["npy", "png"])
def test_a_height_map_past_the_node_limit_is_refused_before_it_is_read(tmp_path, capsys, ext):
    # 5001 x 5001 nodes (MAX_TERRAIN_NODES is 25 million): the generators' and meshes' grids
    # were checked, a height map's was read whole (for a .npy, 100 MB here) and flown.
    from PIL import Image

    path = tmp_path / f"big.{ext}"
    if ext == "npy":
        np.save(path, np.zeros((5001, 5001), dtype=np.float32))
    else:
        Image.fromarray(np.zeros((5001, 5001), dtype=np.uint8)).save(path)
    err = _refused(capsys, [*FLY, "--terrain", str(path), "--terrain-size", "400x400",
                            "--out", str(tmp_path / "o")])
    assert "5001 x 5001, more than 25,000,000 nodes" in err


@pytest.mark.parametrize(("terrain", "size", "says"), [
    ("props", "0.5x0.5", "props needs an area of at least 1 x 1 m"),  # was "high - low < 0"
    ("two_pits", "1x100", "each side must be more than 1.4 m"),  # was the ActionSet's bounds
])
def test_an_area_smaller_than_the_actions_is_named(tmp_path, capsys, terrain, size, says):
    assert says in _refused(capsys, [*FLY, "--terrain", terrain, "--terrain-size", size,
                                     "--out", str(tmp_path / "o")])


@pytest.mark.parametrize(("flag", "value"), [
    ("--duration", "-1"), ("--duration", "nan"),  # both served nothing and exited 0
    ("--speed", "inf"),  # accepted: an unpaced vehicle
    ("--seed", "-1"),  # numpy's "expected non-negative integer"
    ("--range-fault", "stuck@nan"), ("--range-fault", "low@-1m"), ("--range-fault", "low@xm"),
    ("--pilot-takeover", "-1"), ("--pilot-takeover", "nan"),
    ("--stats", "{tmp}/no/such/folder/stats.json"),  # refused only when written, at the end
])
def test_a_bad_sitl_flag_is_refused_before_it_serves(tmp_path, capsys, flag, value):
    err = _refused(capsys, ["sitl", "--duration", "1", flag, value.format(tmp=tmp_path)])
    assert flag in err


def test_a_sitl_port_in_use_or_a_bad_host_is_named(capsys):
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        err = _refused(capsys, ["sitl", "--duration", "1", "--port", str(port)])
    assert f"cannot listen on udp 127.0.0.1:{port}: Address already in use" in err
    err = _refused(capsys, ["sitl", "--duration", "1", "--host", "no-such-host.invalid"])
    assert "cannot listen on udp no-such-host.invalid" in err


def test_a_fly_link_port_in_use_is_named_in_words(tmp_path, capsys):
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        err = _refused(capsys, [*FLY[:1], "--link", f"udpin:127.0.0.1:{port}", "--steps", "1",
                                "--link-timeout", "5", "--quiet", "--rerun", "off",
                                "--out", str(tmp_path / "o")])
    # Was "cannot open udpin:...: [Errno 98] Address already in use".
    assert f"cannot open udpin:127.0.0.1:{port}: Address already in use" in err, err
    assert "Errno" not in err and not (tmp_path / "o").exists()


@pytest.mark.parametrize("doc", ["{tmp}/no/such/folder/faults.md", "{tmp}/plain.md"])
def test_a_bad_campaign_doc_is_refused_before_any_flight(tmp_path, capsys, doc):
    # Refused only after every flight of the campaign, when the table was written into it.
    (tmp_path / "plain.md").write_text("no campaign markers here\n")
    _refused(capsys, ["faults", "--seeds", "1", "--steps", "1", "--quiet", "--doc",
                      doc.format(tmp=tmp_path), "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("value", ["1e308", "0.3", "-1", "nan"])
def test_a_crash_clearance_a_fault_free_flight_could_break_is_refused(tmp_path, capsys, value):
    # 1e308 was accepted: every run of the campaign then counted as crashed. The altitude
    # check keeps a flight 0.3 m (MIN_CLEARANCE_M) over the terrain's highest point.
    err = _refused(capsys, ["faults", "--seeds", "1", "--steps", "1", "--quiet",
                            "--clearance", value, "--out", str(tmp_path / "o")])
    assert "--clearance must be >= 0 m and below 0.3 m" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv", [[*FLY, "--out", ""], ["fly", "--resume", ""],
                                  ["experiment", "--out", ""], ["faults", "--resume", ""]])
def test_an_empty_folder_name_is_refused(capsys, argv):
    # "" is the working directory to Path: `fly --out ""` said " is not empty" of it.
    assert "must name a folder" in _refused(capsys, argv)


@pytest.mark.parametrize("argv", [[*FLY, "--config", "/dev/zero"],
                                  ["experiment", "--sweep", "/dev/zero"],
                                  [*FLY, "--signing-key", "/dev/zero"]])
def test_an_endless_file_is_refused_not_read_for_ever(tmp_path, capsys, argv):
    # Each was read whole: memory filled until the process was killed (not run here before
    # the fix, for that reason: a 20 s probe grew without end).
    assert "more than" in _refused(capsys, [*argv, "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def _deep(tmp_path, length: int) -> str:
    """A path under tmp_path of `length` bytes, in 200-byte folder names (NAME_MAX: 255)."""
    path = str(tmp_path / "deep")
    while len(path) + 201 < length:
        path += "/" + "d" * 200
    return path + "/" + "e" * (length - len(path) - 1)


@pytest.mark.parametrize("command", [FLY, ["experiment", "--trials", "1", "--steps", "1",
                                           "--quiet"], ["faults", "--seeds", "1"]])
def test_an_output_folder_too_deep_for_its_files_is_refused_before_it_is_made(
        tmp_path, capsys, command):
    # A 4,080-byte --out was made (its parents too), then the flight refused at its first
    # log ("observations.csv: File name too long") and left the folder and its .lock.
    err = _refused(capsys, [*command, "--out", _deep(tmp_path, 4080)])
    assert "(PATH_MAX)" in err and "at most 3,807 bytes" in err, err
    assert not (tmp_path / "deep").exists()


def test_an_output_folder_within_the_room_flies(tmp_path):
    assert main([*FLY, "--out", _deep(tmp_path, 3807)]) == 0


def test_an_endless_campaign_doc_is_refused_in_one_line(tmp_path):
    from tests.support import limited_bopomdp

    # --doc /dev/zero was read whole: memory filled (here, under a 4 GB cap: "out of
    # memory", the cause unnamed).
    done = limited_bopomdp(["faults", "--doc", "/dev/zero", "--seeds", "1", "--out",
                            str(tmp_path / "c")], address_space=4 << 30)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "--doc /dev/zero: more than 16 MiB" in done.stderr
    assert not (tmp_path / "c").exists()


def test_too_few_open_files_is_named_with_the_way_out(tmp_path):
    import resource
    import subprocess
    import sys

    from tests.support import ROOT

    def few_files() -> None:  # in the child: 16 descriptors (the pool's pipes need more)
        resource.setrlimit(resource.RLIMIT_NOFILE, (16, 16))

    done = subprocess.run([sys.executable, "-m", "flight.cli", "experiment", "--trials", "1",
                           "--steps", "2", "--workers", "2", "--quiet", "--out",
                           str(tmp_path / "e")], cwd=ROOT, capture_output=True, text=True,
                          timeout=300, preexec_fn=few_files)
    # Was "bopomdp: error: [Errno 24] Too many open files".
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "Too many open files (EMFILE); raise the open-files limit (ulimit -n)" in done.stderr
