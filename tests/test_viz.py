"""The rerun recording of a flight, read back with rerun's own reader."""

import multiprocessing
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flight.cli import main
from flight.output.recorder import FlightRecorder, RecorderError, VizConfig
from flight.output.rerun_logger import ENTITIES
from flight.output.rrd import read_entities, recording_complete
from tests.support import concurrently

PER_STEP = ["world/belief", "world/path", "world/rays", "world/hits", "maps/std/image",
            "maps/error/image", "maps/path", "plots/reward", "plots/accumulated_reward",
            "plots/rmse", "plots/wrmse", "plots/mnll", "plots/planning_time_s",
            "plots/fit_time_s", "plots/lengthscale_m", "plots/signal_std_m",
            "plots/noise_std_m", "plots/prior_mean_m"]
# A step's plan and candidates are drawn on the step before, from where the vehicle is.
PLANNED = ["world/plan", "world/candidates"]


@pytest.fixture(scope="module")
def kinematic_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("viz") / "run"
    status = main(["fly", "--link", "kinematic", "--steps", "3", "--seed", "4", "--out",
                   str(out), "--quiet"])
    assert status == 0
    return out


def test_every_entity_is_logged_once_per_step(kinematic_run):
    entities = {k.lstrip("/"): v for k, v in read_entities(kinematic_run / "flight.rrd").items()}
    for name in ("world/terrain", "world/north", "maps/std/scale", "maps/error/scale"):
        assert entities[name]["static"], name
    for name in PER_STEP + ["world/vehicle/estimate"]:
        assert name in entities, name
        assert entities[name]["steps"] == {1: 1, 2: 1, 3: 1}, name
    for name in PLANNED:
        assert entities[name]["steps"] == {0: 1, 1: 1, 2: 1}, name
    # The kinematic world has no true attitude to show and no controller to track with.
    assert "world/vehicle/true" not in entities
    assert set(PER_STEP + PLANNED) <= set(ENTITIES)


def test_the_file_is_complete_only_after_close(tmp_path):
    path = tmp_path / "f.rrd"
    rec = FlightRecorder(VizConfig("file", path=path))
    for step in range(50):
        rec.scalars(step, {"reward": float(step)})
    rec.close()
    rows = read_entities(path)["/plots/reward"]
    assert sorted(rows["steps"]) == list(range(50))
    assert recording_complete(path)
    # A recording cut short (a crash mid-write) has no footer, and is told apart.
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(path.read_bytes()[: len(path.read_bytes()) - 64])
    assert not recording_complete(cut)


def test_a_flight_recording_is_complete(kinematic_run):
    assert recording_complete(kinematic_run / "flight.rrd")


def test_rerun_off_writes_nothing(tmp_path):
    out = tmp_path / "run"
    assert main(["fly", "--link", "kinematic", "--steps", "1", "--out", str(out), "--quiet",
                 "--rerun", "off"]) == 0
    assert not (out / "flight.rrd").exists()
    assert (out / "observations.csv").exists()


def test_view_check_lists_the_recording(kinematic_run, capsys):
    # In this process: the listing is the subject (the damaged-recording test below runs
    # `view` as a child, for what reaches the terminal).
    capsys.readouterr()
    assert main(["view", str(kinematic_run), "--check"]) == 0
    listing = capsys.readouterr().out
    assert "/world/belief: 3 rows, 3 steps" in listing
    assert "/world/terrain: 1 rows, static" in listing


def _view(*argv: str) -> subprocess.CompletedProcess:
    """`bopomdp view ARGV` with no display: the viewer itself can never start."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return subprocess.run([sys.executable, "-m", "flight.cli", "view", *argv], env=env,
                          capture_output=True, text=True, check=False, timeout=300)


def test_a_damaged_recording_is_one_line_for_check_screenshot_and_viewer(kinematic_run,
                                                                        tmp_path):
    # --screenshot of random bytes drew rerun's welcome page and exited 0; --check of a
    # recording cut short printed rerun's own WARN line before the error; `view RUN` did
    # not read the recording at all and handed it to the viewer (here: "no display").
    garbage = tmp_path / "garbage.rrd"
    garbage.write_bytes(np.random.default_rng(0).bytes(5000))
    cut = tmp_path / "cut.rrd"
    whole = (kinematic_run / "flight.rrd").read_bytes()
    cut.write_bytes(whole[:2000])  # within its first messages: nothing readable
    half = tmp_path / "half.rrd"
    half.write_bytes(whole[: len(whole) // 2])
    # Five independent commands: run at once (each a child of its own), checked in turn.
    *damaged, halved = concurrently(*(lambda argv=argv: _view(*argv) for argv in (
        [str(garbage), "--screenshot", str(tmp_path / "shot.png")], [str(cut), "--check"],
        [str(garbage)], [str(cut)], [str(half)])))
    for done in damaged:
        assert done.returncode == 2, done.stderr
        assert done.stderr.startswith("bopomdp: error: cannot read recording"), done.stderr
        assert done.stderr.count("\n") == 1, done.stderr
    assert not (tmp_path / "shot.png").exists()
    # Cut after its first chunks (a killed flight's: no footer), rerun's reader streams what
    # there is, and the viewer is asked for (no display here: that refusal, not the reader's).
    assert read_entities(half) and not recording_complete(half)
    done = halved
    assert done.returncode == 2 and "no display to open the viewer" in done.stderr, done.stderr


@pytest.mark.parametrize("argv", [["view", "/nonexistent/run"],
                                  ["fly", "--link", "kinematic", "--rerun", "sometimes"],
                                  ["fly", "--link", "kinematic", "--rerun", "connect"],
                                  ["fly", "--link", "kinematic", "--rerun", "off", "x"]])
def test_bad_viz_arguments_are_one_line_errors(argv, tmp_path, capsys):
    if argv[0] == "fly":
        argv = argv + ["--out", str(tmp_path / "o"), "--steps", "1"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("bopomdp: error:") and "\n" not in err
    # A recorder process started ahead of the flight is stopped, not left behind.
    assert multiprocessing.active_children() == []


def test_std_image_shrinks_where_the_drone_flew(kinematic_run):
    from rerun.chunk import RrdReader

    # Read the last std image back and check it is darker (more certain) somewhere.
    images = []
    for chunk in RrdReader(str(kinematic_run / "flight.rrd")).stream():
        if str(chunk.entity_path) == "/maps/std/image":
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                if name.endswith("buffer"):
                    images.extend(batch.column(name).to_pylist())
    assert images, "no std image in the recording"
    last = np.asarray(images[-1][0] if isinstance(images[-1][0], list) else images[-1],
                      dtype=np.uint8)
    assert last.min() < last.max()


def test_a_twin_flight_logs_true_and_estimated_poses(tmp_path):
    out = tmp_path / "twin"
    assert main(["fly", "--steps", "2", "--seed", "1", "--out", str(out), "--quiet"]) == 0
    entities = {k.lstrip("/"): v for k, v in read_entities(out / "flight.rrd").items()}
    for name in PER_STEP + ["plots/tracking_error_m"]:
        assert entities[name]["steps"] == {1: 1, 2: 1}, name
    for name in PLANNED:
        assert entities[name]["steps"] == {0: 1, 1: 1}, name
    for who in ("true", "estimate"):
        pose = entities[f"world/vehicle/{who}"]
        # The twin's trace runs at 10 Hz over actions of about a second: several poses per
        # step, each stamped with its step.
        assert set(pose["steps"]) == {1, 2}
        assert min(pose["steps"].values()) >= 5
        assert entities[f"world/vehicle/{who}/body"]["static"]
    assert recording_complete(out / "flight.rrd")


CRASH = """
import os, sys, time
from flight.output.recorder import FlightRecorder, VizConfig
rec = FlightRecorder(VizConfig("file", path=sys.argv[1]))
for step in range(1, 6):
    rec.scalars(step, {"reward": float(step)})
time.sleep(0.5)  # the steps reach the recorder's process; then a crash, no close()
os._exit(1)
"""


def test_a_crashed_flight_still_leaves_a_complete_recording(tmp_path):
    # A script without a __main__ guard, too: the recorder's process must not re-run it.
    path = tmp_path / "crash.rrd"
    done = subprocess.run([sys.executable, "-c", CRASH, str(path)], capture_output=True,
                          text=True, timeout=60, check=False,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 1, done.stderr
    # The recorder's process outlives the crash to finish the file; it shares the captured
    # stderr, so run() returned only once it had exited: the event, the file then complete.
    assert recording_complete(path)
    assert read_entities(path)["/plots/reward"]["steps"] == {s: 1 for s in range(1, 6)}


def test_a_recorder_that_cannot_start_is_a_one_line_error():
    rec = FlightRecorder(VizConfig("connect", url="not-a-url"))
    with pytest.raises(RecorderError, match="cannot start the rerun recording") as info:
        rec.scalars(1, {"reward": 1.0})
        rec.close()  # raises if the first call came before the child gave up
    assert "\n" not in str(info.value)
    assert not rec.enabled
    rec.close()  # nothing left to finish


def test_an_unwritable_recording_path_is_an_error_at_once(tmp_path):
    with pytest.raises(OSError):
        FlightRecorder(VizConfig("file", path=tmp_path))  # a directory


def _scalar_series(path: Path, entity: str) -> dict[int, float]:
    """step -> value of one plots/ entity, read back with rerun's reader."""
    from rerun.chunk import RrdReader

    series = {}
    for chunk in RrdReader(str(path)).stream():
        if str(chunk.entity_path) == entity and not chunk.is_static:  # static: its style
            batch = chunk.to_record_batch()
            for step, value in zip(batch.column("step").to_pylist(),
                                   batch.column("Scalars:scalars").to_pylist(), strict=True):
                series[int(step)] = float(value[0])
    return series


def test_the_recorders_copy_of_the_belief_plots_the_flights_metrics(tmp_path):
    # The child process keeps its own copy of the belief from the observations it is sent;
    # its metrics must be those of the flight's own GP, including after the flight drops
    # observations (truncate), after it changes the hyper-parameters (a refit, into a new GP
    # or in place) and after a learned prior mean moves (the factor kept).
    from dataclasses import replace

    from planner.gp import GaussianProcess
    from planner.kernels import RBF
    from planner.metrics import mnll, rmse, wrmse
    from twin.models.terrain_gen import make_terrain

    terrain = make_terrain("hills", np.random.default_rng(0))
    rng = np.random.default_rng(1)
    gp = GaussianProcess(RBF(variance=1.0, lengthscale=1.0), noise_var=0.05 ** 2)
    path = tmp_path / "b.rrd"
    rec = FlightRecorder(VizConfig("file", path=path, grid=30))
    n = 30
    gx, gy = np.meshgrid(np.linspace(*terrain.x_range, n), np.linspace(*terrain.y_range, n))
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    expected = {}
    for step in range(1, 8):
        if step == 3:
            gp.truncate(gp.n - 4)  # old rows dropped, then new ones: the copy starts again
        if step == 4:
            gp.kernel = replace(gp.kernel, lengthscale=0.7)  # as a refit would
            gp_new = GaussianProcess(gp.kernel, gp.noise_var)
            gp_new.add(gp.X, gp.y)
            gp = gp_new
        if step == 5:
            gp.set_hyperparameters(RBF(variance=0.4, lengthscale=0.9), 0.03 ** 2)
        if step == 6:
            gp.set_prior_mean(0.3, (0.05, -0.02))  # a learned mean: same factor and epoch
        X = rng.uniform(-2.0, 2.0, (8, 2))
        gp.add(X, terrain.height(X) + rng.normal(0.0, 0.05, 8))
        rec.belief(step, terrain, gp)
        post = gp.posterior(pts, grad=False)
        truth = terrain.height(pts)
        expected[step] = {"rmse": rmse(post.mean, truth),
                          "wrmse": wrmse(post.mean, truth, terrain.gradient(pts)),
                          "mnll": mnll(post.mean, post.var, truth)}
    rec.close()
    for name in ("rmse", "wrmse", "mnll"):
        got = _scalar_series(path, f"/plots/{name}")
        assert sorted(got) == list(range(1, 8)), name
        for step, value in got.items():
            # Same data, same kernel; the copy conditions in other blocks and the grid cache
            # sums its variance terms in another order, so only rounding may differ.
            assert value == pytest.approx(expected[step][name], rel=1e-9, abs=1e-9), (name, step)


def test_a_continuous_planners_candidates_are_drawn_however_many(tmp_path):
    # bopomdp-continuous widens the root past the five (8 children after 300 iterations):
    # every candidate it tried is one strip, with its own colour and label.
    from rerun.chunk import RrdReader

    out = tmp_path / "continuous"
    assert main(["fly", "--link", "kinematic", "--planner", "bopomdp-continuous", "--steps",
                 "2", "--seed", "4", "--out", str(out), "--quiet"]) == 0
    rows = []
    for chunk in RrdReader(str(out / "flight.rrd")).stream():
        if str(chunk.entity_path) == "/world/candidates":
            batch = chunk.to_record_batch()
            rows += zip(*(batch.column(f"LineStrips3D:{c}").to_pylist()
                          for c in ("strips", "colors", "labels")), strict=True)
    assert len(rows) == 2
    for strips, colors, labels in rows:
        assert len(strips) == len(colors) == len(labels)
        assert len(set(colors)) > 1 or len(strips) == 1  # coloured by value
    assert max(len(strips) for strips, _, _ in rows) > 5
    # Turns between the five are labelled with a tenth of a degree.
    assert any("." in label for _, _, labels in rows for label in labels)


def _belief_copies(path):
    """Per step: (belief_kind, copy_bytes) the recorder's child logged with world/belief."""
    from rerun.chunk import RrdReader

    out = {}
    for chunk in RrdReader(str(path)).stream():
        if str(chunk.entity_path) == "/world/belief":
            batch = chunk.to_record_batch()
            for step, kind, size in zip(batch.column("step").to_pylist(),
                                        batch.column("belief_kind").to_pylist(),
                                        batch.column("copy_bytes").to_pylist(), strict=True):
                out[int(step)] = (kind[0], int(size[0]))
    return out


def test_a_dense_sparse_map_is_drawn_from_a_sparse_copy_of_bounded_memory(tmp_path):
    # 100 steps of 64 readings (6,400): an exact copy would hold a 6,400^2 factor (330 MB)
    # and its grid cache; the sparse copy holds the map's M x M statistics and the readings
    # since its last reset. Refits on the way: summed again (n <= refit_resum) and
    # projected (past it), and a learned prior mean every step.
    from planner.kernels import RBF
    from planner.metrics import rmse
    from planner.sparse import SparseGP, inducing_grid
    from twin.models.terrain_gen import make_terrain

    terrain = make_terrain("hills", np.random.default_rng(0))
    rng = np.random.default_rng(2)
    gp = SparseGP(RBF(0.25, 1.0), terrain.bounds, 0.0025, refit_resum=2000)
    path = tmp_path / "dense.rrd"
    n_grid = 30
    rec = FlightRecorder(VizConfig("file", path=path, grid=n_grid))
    gx, gy = np.meshgrid(np.linspace(*terrain.x_range, n_grid),
                         np.linspace(*terrain.y_range, n_grid))
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    expected, refits = {}, []
    for step in range(1, 101):
        X = rng.uniform(-4.5, 4.5, (64, 2))
        gp.add(X, terrain.height(X) + rng.normal(0.0, 0.05, 64))
        if step % 20 == 0:  # a refit: length scale 1.05, 1.1, ... (never finer)
            gp.set_hyperparameters(RBF(0.25, 1.0 + step / 400), 0.0025 * (1 + step / 100))
            refits.append(gp.last_refit)
        gp.set_prior_mean(0.01 * step, (0.001 * step, 0.0))
        rec.belief(step, terrain, gp)
        expected[step] = rmse(gp.posterior(pts, grad=False).mean, terrain.height(pts))
    rec.close()
    assert refits == ["summed", "projected", "projected", "projected", "projected"]
    got = _scalar_series(path, "/plots/rmse")
    for step, value in got.items():
        # The copy starts from the map's own statistics and adds the same readings in the
        # same blocks: only the pickling round trip lies between, which is exact.
        assert value == pytest.approx(expected[step], rel=1e-9), step
    copies = _belief_copies(path)
    assert sorted(copies) == list(range(1, 101))
    assert {kind for kind, _ in copies.values()} == {"sparse"}
    M = len(inducing_grid(terrain.bounds, 1.0, gp.spacing, gp.max_inducing))  # the most
    # (the length scales only grow). The copy's bound: G, Lu^-1, B^-1 and W (4 M^2
    # doubles), P, T, Z and the readings since its last reset (a refit: at most 20 steps
    # of 64, in storage that doubles).
    bound = 8 * (4 * M * M + 6 * M + 16) + 24 * 2 * 20 * 64
    assert max(size for _, size in copies.values()) <= bound
    assert bound < 8 * gp.n**2 / 20  # a twentieth of the exact copy's factor alone


def test_a_sparse_flight_records_a_sparse_copy(tmp_path):
    out = tmp_path / "run"
    assert main(["fly", "--link", "kinematic", "--belief", "sparse", "--samples-per-action",
                 "64", "--steps", "6", "--seed", "4", "--out", str(out), "--quiet"]) == 0
    copies = _belief_copies(out / "flight.rrd")
    assert sorted(copies) == list(range(1, 7))
    assert {kind for kind, _ in copies.values()} == {"sparse"}


def test_a_screenshot_streamed_to_stdout_is_not_followed_by_the_wrote_line(
        kinematic_run, tmp_path, monkeypatch, capfdbinary):
    """`view --screenshot /dev/stdout` wrote the PNG to stdout, then "wrote /dev/stdout"
    after its end. The picture itself is stood in for (drawing it needs Chromium, about
    a minute: tests/test_viewer_browser.py): what is checked is where the line goes."""
    from flight.output import web_viewer

    picture = b"\x89PNG\r\n\x1a\n-a-picture-"

    def draw(paths, out):
        with open(out, "wb") as fh:  # into the device, as write_atomic does for one
            fh.write(picture)

    monkeypatch.setattr(web_viewer, "screenshot", draw)
    assert main(["view", str(kinematic_run), "--screenshot", "/dev/stdout"]) == 0
    out, err = capfdbinary.readouterr()
    assert out == picture and err == b"wrote /dev/stdout\n"
    shot = tmp_path / "shot.png"  # a file of its own: the line on stdout, as every command's
    assert main(["view", str(kinematic_run), "--screenshot", str(shot)]) == 0
    out, err = capfdbinary.readouterr()
    assert out == f"wrote {shot}\n".encode() and shot.read_bytes() == picture


def test_an_empty_recording_is_one_line_not_a_blank_viewer(tmp_path, capsys):
    # A recording rerun can read that holds nothing but its own properties: --check listed
    # "/__properties", --screenshot photographed an empty viewer, both with exit 0.
    import rerun as rr

    empty = tmp_path / "empty"
    empty.mkdir()
    stream = rr.RecordingStream("someone_else")
    stream.save(str(empty / "flight.rrd"))
    stream.flush()
    stream.disconnect()
    assert set(read_entities(empty / "flight.rrd")) == {"/__properties"}
    for argv in (["--check"], ["--screenshot", str(tmp_path / "shot.png")]):
        assert main(["view", str(empty), *argv]) == 2
        err = capsys.readouterr().err
        assert err == (f"bopomdp: error: recording {empty / 'flight.rrd'} holds nothing to "
                       f"show (no entity logged in it)\n")
    assert not (tmp_path / "shot.png").exists()
