"""Issue 5's end-to-end check: tracking on a rig that `mvtrack calibrate` recovered
from the simulated chessboard recording (not the true rig) is within 20 % of
the error with the true rig, on the same simulated pitch."""

import json

import pytest
from click.testing import CliRunner

from mvtrack.cli import main

#: Allowed ratio of the calibrated-rig error to the true-rig error (issue 5).
ERROR_RATIO = 1.20


def _run(*args):
    res = CliRunner().invoke(main, ["-q", *map(str, args)])
    assert res.exit_code == 0, res.output
    return res.output


@pytest.mark.slow
def test_tracking_on_a_calibrated_rig_is_close_to_the_true_rig(tmp_path):
    sim = tmp_path / "sim"
    _run("simulate", "-o", sim, "--motion", "pitch", "--frames", "40", "--fps", "30", "--size", "320x240",
         "--calibration", "chessboard", "--calib-frames", "24", "--seed", "5", "--noise", "1.0")
    _run("calibrate", sim / "rig_uncalibrated.yaml", sim / "calib.avi", "--target", sim / "target.yaml",
         "--floor", "--reference-frame", "0", "-o", tmp_path / "calibrated.yaml")
    errors = {}
    for name, rig in (("true", sim / "rig.yaml"), ("calibrated", tmp_path / "calibrated.yaml")):
        out = tmp_path / f"{name}.jsonl"
        _run("track", rig, sim / "video.avi", "--body", sim / "body.yaml", "--init", sim / "init.jsonl", "-o", out)
        report = json.loads(_run("evaluate", out, sim / "truth.jsonl", "--body", sim / "body.yaml", "--json"))
        errors[name] = report
    true_mm = errors["true"]["joint_mean_mm"]
    cal_mm = errors["calibrated"]["joint_mean_mm"]
    assert cal_mm <= ERROR_RATIO * true_mm, (cal_mm, true_mm)
