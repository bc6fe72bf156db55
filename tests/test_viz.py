"""The rerun recording of a flight, read back with rerun's own reader."""

import subprocess
import sys

import numpy as np
import pytest

from flight.cli import main
from flight.viz import ENTITIES, FlightRecorder, VizConfig, read_entities, recording_complete

PER_STEP = ["world/belief", "world/path", "world/plan", "world/candidates",
            "world/rays", "world/hits", "maps/std", "maps/error", "plots/reward",
            "plots/accumulated_reward", "plots/rmse", "plots/wrmse", "plots/mnll",
            "plots/planning_time_s"]


@pytest.fixture(scope="module")
def kinematic_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("viz") / "run"
    status = main(["fly", "--link", "kinematic", "--steps", "3", "--seed", "4", "--out",
                   str(out), "--quiet"])
    assert status == 0
    return out


def test_every_entity_is_logged_once_per_step(kinematic_run):
    entities = {k.lstrip("/"): v for k, v in read_entities(kinematic_run / "flight.rrd").items()}
    assert entities["world/terrain"]["static"]
    for name in PER_STEP + ["world/vehicle/estimate"]:
        assert name in entities, name
        assert entities[name]["steps"] == {1: 1, 2: 1, 3: 1}, name
    # The kinematic world has no true attitude to show and no controller to track with.
    assert "world/vehicle/true" not in entities
    assert set(PER_STEP) <= set(ENTITIES)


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


def test_view_check_lists_the_recording(kinematic_run):
    done = subprocess.run([sys.executable, "-m", "flight.cli", "view", str(kinematic_run),
                           "--check"], capture_output=True, text=True, check=False)
    assert done.returncode == 0
    assert "/world/belief: 3 rows, 3 steps" in done.stdout
    assert "/world/terrain: 1 rows, static" in done.stdout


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


def test_std_image_shrinks_where_the_drone_flew(kinematic_run):
    from rerun.chunk import RrdReader

    # Read the last std image back and check it is darker (more certain) somewhere.
    images = []
    for chunk in RrdReader(str(kinematic_run / "flight.rrd")).stream():
        if str(chunk.entity_path) == "/maps/std":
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
    for who in ("true", "estimate"):
        pose = entities[f"world/vehicle/{who}"]
        # The twin's trace runs at 10 Hz over actions of about a second: several poses per
        # step, each stamped with its step.
        assert set(pose["steps"]) == {1, 2}
        assert min(pose["steps"].values()) >= 5
        assert entities[f"world/vehicle/{who}/body"]["static"]
    assert recording_complete(out / "flight.rrd")
