"""Bad input and faults across the commands: one pinned error line and exit code, or a flagged frame.

Every case ends either in ``mvtrack <command>: error: <message>`` (exactly one
line on stderr, no traceback) with the exit code of its error class
(:mod:`mvtrack.errors`: 2 usage, 3 input file, 4 video, 5 renderer,
6 tracking, 7 output), or in frames whose status / flags say what happened.
No failed command leaves a partial file: outputs either do not appear, or
(streamed pose files) hold a valid prefix of complete lines.

Captures are tiny synthetic sequences (4 views of 160x120, a few dozen
frames) in folders whose names contain spaces.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mvtrack.bench.memory import ring_cameras, synth_capture
from mvtrack.body import load_default_body
from mvtrack.cli import main
from mvtrack.errors import MvtrackError
from mvtrack.evaluate import evaluate
from mvtrack.kinematics import Pose, apply_increment, pose_from_world, rest_pose
from mvtrack.posefile import PoseFrame, PoseReader, parse_pose_line, read_poses, truncate_to_complete
from mvtrack.rig import parse_rig
from mvtrack.rotations import exp_so3
from mvtrack.tracker import MAX_ROOT_SPEED, MAX_ROTATION_SPEED, pose_jump

N_FRAMES = 16


# ---------------------------------------------------------------------------
# fixtures and helpers


@pytest.fixture(scope="module")
def body():
    return load_default_body()


@pytest.fixture(scope="module")
def cap(tmp_path_factory):
    """A good quad capture, its tracked poses, and a scratch folder (all with spaces in the path)."""
    root = tmp_path_factory.mktemp("reliability") / "capture with spaces"
    c = synth_capture(root, N_FRAMES)
    c["dir"] = root
    c["poses"] = str(root / "tracked poses.jsonl")
    res = cli("track", c["rig"], *c["videos"], "--body", c["body"], "--init", c["init"], "-o", c["poses"])
    assert res.exit_code == 0, res.output
    return c


def cli(*args):
    return CliRunner().invoke(main, ["-q", *map(str, args)])


def listing(folder) -> list[str]:
    return sorted(os.listdir(folder))


def error_line(res, code: int, command: str) -> str:
    """The error line of a failed command (checked: exit code, no traceback, exactly one error
    line, the last one; log lines ``mvtrack: ...`` before it are warnings); its message."""
    assert res.exit_code == code, (res.exit_code, res.output, res.exception)
    assert "Traceback" not in res.output
    lines = res.stderr.strip().splitlines()
    prefix = f"mvtrack {command}: error: "
    assert lines and lines[-1].startswith(prefix), res.stderr
    assert all(line.startswith("mvtrack: ") and ": error: " not in line for line in lines[:-1]), res.stderr
    return lines[-1][len(prefix):]


def usage_error(res) -> str:
    """click's usage error (exit 2): the last line ``Error: ...``."""
    assert res.exit_code == 2, (res.exit_code, res.output)
    assert "Traceback" not in res.output
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("Error: ")
    return last[len("Error: "):]


def track_args(c, out, rig=None, videos=None, body=None, init=None):
    return ["track", rig or c["rig"], *(videos or c["videos"]), "--body", body or c["body"],
            "--init", init or c["init"], "-o", out]


def write(folder, name, text) -> str:
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, name)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(text)
    return path


def rig_doc(c) -> dict:
    with open(c["rig"], encoding="utf-8") as fh:
        return yaml.safe_load(fh)


def track_fails(c, tmp_path, code, *, message, **kw):
    """Run track with one bad input; check the pinned message and that no output appeared."""
    out = tmp_path / "out dir" / "poses.jsonl"
    res = cli(*track_args(c, out, **kw))
    assert error_line(res, code, "track") == message
    assert not out.exists() and not out.parent.exists()


# ---------------------------------------------------------------------------
# bad configuration files (exit 3)


def _rig_cases():
    def edit(path, value):
        def fn(doc):
            node = doc
            for k in path[:-1]:
                node = node[k]
            node[path[-1]] = value
            return yaml.safe_dump(doc, sort_keys=False)
        return fn

    return [
        ("malformed", lambda doc: "fps: [30\n", "malformed YAML: line 2, column 1: expected ',' or ']', "
                                                "but got '<stream end>'"),
        ("type", edit(["fps"], "thirty"), "fps: expected a number, got str"),
        ("shape", edit(["cameras", "cam2", "K"], [[150.0, 0.0, 79.5], [0.0, 150.0, 59.5]]),
         "cameras.cam2.K: expected 3x3, got 2x3"),
        ("nan", edit(["cameras", "cam1", "t_world_cam"], [float("nan"), 0.0, 1.0]),
         "cameras.cam1.t_world_cam: expected finite numbers, got NaN or inf"),
        ("inf", edit(["fps"], float("inf")), "fps: expected a finite number, got inf"),
        ("not a rotation", edit(["cameras", "cam3", "R_world_cam"], [[2.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]),
         "cameras.cam3.R_world_cam: not a rotation matrix (|R^T R - I| = 3)"),
        ("reflection", edit(["cameras", "cam3", "R_world_cam"], [[-1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]),
         "cameras.cam3.R_world_cam: not a rotation matrix (determinant -1: a reflection)"),
        ("unknown key", edit(["cameras", "cam1", "focal"], 3.0),
         "cameras.cam1.focal: unknown key (allowed: K, R_world_cam, dist, size, t_world_cam)"),
    ]


@pytest.mark.parametrize("name,make,message", _rig_cases(), ids=[c[0] for c in _rig_cases()])
def test_bad_rig(cap, tmp_path, name, make, message):
    path = write(tmp_path, "my rig.yaml", make(rig_doc(cap)))
    # YAML errors name the file by its base name (and the key path)
    track_fails(cap, tmp_path, 3, message=f"my rig.yaml: {message}", rig=path)


def test_bad_body(cap, tmp_path):
    with open(cap["body"], encoding="utf-8") as fh:
        text = fh.read()
    cases = [
        (text.replace("joint: [0.0, 0.0, 1.02]", "joint: [0.0, .nan, 1.02]", 1),
         "parts.abdomen.joint: expected finite numbers, got NaN or inf"),
        (text.replace("dof: [tx, ty, tz, rx, ry, rz]", "dof: [tx, ty, tz, rx, ry, rq]", 1), None),
        ("parts: {a: 1}\n", "parts.a: expected a mapping, got int"),
        ("parts:\n  a: [1\n", None),
    ]
    assert cases[0][0] != text and cases[1][0] != text
    for k, (bad, message) in enumerate(cases):
        path = write(tmp_path, f"body {k}.yaml", bad)
        out = tmp_path / f"out {k}" / "p.jsonl"
        msg = error_line(cli(*track_args(cap, out, body=path)), 3, "track")
        assert msg.startswith(f"body {k}.yaml: ")
        if message:
            assert msg == f"body {k}.yaml: {message}"
        assert not out.parent.exists()


# ---------------------------------------------------------------------------
# bad initial poses (exit 3)


def _init_line(cap) -> dict:
    with open(cap["init"], encoding="utf-8") as fh:
        return json.loads(fh.readline())


def test_bad_init_pose(cap, body, tmp_path):
    good = _init_line(cap)
    names = ", ".join(body.names)

    def variant(fn):
        obj = json.loads(json.dumps(good))
        fn(obj)
        return json.dumps(obj) + "\n"

    cases = [
        ("missing part", variant(lambda o: o["parts"].pop("forearm_l")),
         f"frame 0: part 'forearm_l' missing (the body has {names})"),
        ("nan", variant(lambda o: o["parts"]["head"]["t_world_part"].__setitem__(1, float("nan"))),
         "line 1: parts.head.t_world_part: NaN or inf"),
        ("inf", variant(lambda o: o["parts"]["chest"]["R_world_part"][0].__setitem__(0, float("inf"))),
         "line 1: parts.chest.R_world_part: NaN or inf"),
        ("not a rotation", variant(lambda o: o["parts"]["waist"]["R_world_part"][2].__setitem__(2, 2.0)),
         "line 1: parts.waist.R_world_part: not a rotation matrix"),
        ("shape", variant(lambda o: o["parts"]["waist"]["R_world_part"].pop()),
         "line 1: parts.waist.R_world_part: expected 3x3, got 2x3"),
        ("type", variant(lambda o: o.__setitem__("frame", "zero")),
         "line 1: frame: expected a non-negative integer, got 'zero'"),
        ("not json", "{frame: 0}\n", "line 1: not valid JSON (Expecting property name enclosed in double quotes)"),
        ("empty", "", "no pose in the file"),
        ("only a cut line", json.dumps(good)[:200], "no pose in the file"),
    ]
    for name, text, message in cases:
        path = write(tmp_path, f"init {name}.jsonl", text)
        out = tmp_path / "o" / f"{name}.jsonl"
        assert error_line(cli(*track_args(cap, out, init=path)), 3, "track") == f"{path}: {message}", name
        assert not out.parent.exists()
    res = cli(*track_args(cap, tmp_path / "o.jsonl", init=cap["videos"][0]))
    assert error_line(res, 3, "track") == f"{cap['videos'][0]}: not a text (JSONL) file"


def test_an_untrusted_initial_pose_is_tracked_with_a_warning(cap, tmp_path):
    """fit-init writes ``poor_fit`` when the silhouettes did not match: track starts from it, saying so."""
    line = _init_line(cap)
    line["status"] = "poor_fit"
    path = write(tmp_path, "init poor.jsonl", json.dumps(line) + "\n")
    out = tmp_path / "poses.jsonl"
    res = cli(*track_args(cap, out, init=path), "--frames", "3")
    assert res.exit_code == 0, res.output
    assert (f"mvtrack: {path}: the initial pose (frame 0) has status 'poor_fit': the track starts from a pose "
            "that is not trusted (fit-init's silhouettes did not match it: check its overlays)") in res.stderr
    assert "has status" not in cli(*track_args(cap, tmp_path / "p2.jsonl"), "--frames", "3").stderr


# ---------------------------------------------------------------------------
# bad videos (exit 4)


def test_video_that_cannot_be_opened(cap, tmp_path):
    garbage = tmp_path / "not a video.avi"
    garbage.write_bytes(b"RIFF" + bytes(range(256)) * 40)
    track_fails(cap, tmp_path, 4, videos=[str(garbage)],
                message=f"{garbage}: cannot open as a video (unknown format or codec, or damaged)")
    missing = tmp_path / "missing.avi"
    track_fails(cap, tmp_path, 4, videos=[str(missing)], message=f"{missing}: file not found")
    empty = tmp_path / "empty.avi"
    empty.write_bytes(b"")
    track_fails(cap, tmp_path, 4, videos=[str(empty)], message=f"{empty}: video is empty (0 bytes)")
    track_fails(cap, tmp_path, 4, videos=[str(tmp_path)], message=f"{tmp_path}: is a folder without images (.png, .jpg, .jpeg, .bmp, .tif, .tiff), not a video")


def test_empty_video(cap, tmp_path):
    from mvtrack.rig import load_rig
    from mvtrack.video import VideoSink

    path = tmp_path / "no frames.avi"
    VideoSink(load_rig(cap["rig"]), path).close()
    track_fails(cap, tmp_path, 4, videos=[str(path)], message=f"{path}: video is empty (no frames)")


def test_truncated_video_leaves_a_valid_prefix(cap, tmp_path):
    data = open(cap["videos"][0], "rb").read()
    cut = tmp_path / "cut video.avi"
    cut.write_bytes(data[: int(len(data) * 0.55)])
    out = tmp_path / "poses.jsonl"
    # the key-frame re-fits' background (a temporal median of the whole video) is not causal:
    # a cut video has another one, so the prefix is compared without them
    causal = ["--no-refit", "--no-silhouette"]
    msg = error_line(cli(*track_args(cap, out, videos=[str(cut)]), *causal), 4, "track")
    frames = read_poses(out, strict=True)       # complete lines only
    k = len(frames)
    assert 0 < k < N_FRAMES and [f.frame for f in frames] == list(range(k))
    assert msg == (f"{cut}: ends early at frame {k}: last readable frame {k - 1}; "
                   f"the file header says {N_FRAMES} frames")
    full = tmp_path / "full.jsonl"
    assert cli(*track_args(cap, full), *causal).exit_code == 0
    good = read_poses(full)
    for a, b in zip(frames, good):
        assert all(np.array_equal(a.parts[n], b.parts[n]) for n in a.parts)


def test_frames_of_the_wrong_size(cap, tmp_path):
    small = synth_capture(tmp_path / "small", 3, cameras=ring_cameras(size=(120, 90)), truth=False)
    track_fails(cap, tmp_path, 4, videos=small["videos"],
                message=f"{small['videos'][0]}: frame size 240x180 does not match the rig: expected 320x240 "
                        "(2x2 tiles of 160x120)")


def test_quad_video_for_a_separate_rig(cap, tmp_path):
    doc = rig_doc(cap)
    doc["layout"] = {"kind": "separate"}
    rig = write(tmp_path, "separate rig.yaml", yaml.safe_dump(doc, sort_keys=False))
    track_fails(cap, tmp_path, 4, rig=rig,
                message="a separate-video rig takes one video per camera (cam1, cam2, cam3, cam4): "
                        "expected 4 files, got 1")
    track_fails(cap, tmp_path, 4, rig=rig, videos=cap["videos"] * 4,
                message=f"{cap['videos'][0]}: frame size 320x240 does not match camera cam1: expected 160x120")
    track_fails(cap, tmp_path, 4, videos=cap["videos"] * 2,
                message=f"a quad rig takes exactly one video, got 2 ({cap['videos'][0]}, {cap['videos'][0]})")


def test_start_past_the_end(cap, tmp_path):
    out = tmp_path / "p.jsonl"
    res = cli(*track_args(cap, out), "--start", "99")
    assert error_line(res, 4, "track") == (f"{cap['videos'][0]}: start frame 99 is past the end "
                                           f"(the video has {N_FRAMES} frames, last frame {N_FRAMES - 1})")
    assert not out.exists()


# ---------------------------------------------------------------------------
# outputs that cannot be written (exit 7)


def test_outputs_that_cannot_be_written(cap, tmp_path):
    blocker = tmp_path / "a file"
    blocker.write_text("x")
    under_file = blocker / "sub" / "poses.jsonl"
    res = cli(*track_args(cap, under_file))
    assert error_line(res, 7, "track") == (f"{blocker / 'sub'}: cannot create output folder: "
                                           f"{blocker} is a file, not a folder")
    res = cli(*track_args(cap, "/proc/mvtrack-test/poses.jsonl"))
    assert error_line(res, 7, "track") == "/proc/mvtrack-test: cannot create output folder: No such file or directory"
    res = cli(*track_args(cap, tmp_path))
    assert error_line(res, 7, "track") == f"{tmp_path}: cannot write: Is a directory"
    res = cli(*track_args(cap, "/dev/full"))
    assert error_line(res, 7, "track") == "/dev/full: cannot write: No space left on device"
    assert listing(tmp_path) == ["a file"]


def test_output_folders_are_created_and_devices_written_in_place(cap, tmp_path):
    out = tmp_path / "new folder" / "deeper still" / "poses.jsonl"
    res = cli(*track_args(cap, out), "--frames", "3")
    assert res.exit_code == 0, res.output
    assert len(read_poses(out, strict=True)) == 3
    # /dev/null through a link: written in place (a renamed temporary file would replace the device)
    link = tmp_path / "discard.bvh"
    link.symlink_to(os.devnull)
    for args in (track_args(cap, os.devnull) + ["--frames", "2"],
                 ["export", "bvh", cap["poses"], "--body", cap["body"], "--fps", "30", "-o", link]):
        res = cli(*args)
        assert res.exit_code == 0, res.output
    assert os.path.islink(link) and not os.path.isfile(os.devnull)
    assert not [n for n in os.listdir(os.path.dirname(os.devnull)) if n.startswith(".null.")]


def test_atomic_outputs_of_the_other_commands(cap, tmp_path):
    blocker = tmp_path / "a file"
    blocker.write_text("x")
    P, B = cap["poses"], cap["body"]
    msg_under = f"{blocker}: cannot create output folder: {blocker} is a file, not a folder"
    cases = [
        ("export", ["export", "bvh", P, "--body", B, "--fps", "30", "-o", blocker / "x.bvh"], msg_under),
        ("export", ["export", "trc", P, "--body", B, "--fps", "30", "-o", tmp_path],
         f"{tmp_path}: is a folder, expected a file name"),
        ("export", ["export", "c3d", P, "--body", B, "--fps", "30", "-o", "/dev/full"],
         "/dev/full: cannot write: No space left on device"),
        ("evaluate", ["evaluate", P, cap["truth"], "--body", B, "--csv", blocker / "e.csv"], msg_under),
        ("evaluate", ["evaluate", P, cap["truth"], "--body", B, "--csv", "/proc/e.csv"],
         "/proc/e.csv: cannot write: No such file or directory"),
        ("plot", ["plot", P, "--body", B, "-o", tmp_path], f"{tmp_path}: is a folder, expected a file name"),
        ("overlay", ["overlay", cap["rig"], *cap["videos"], P, "--body", B, "-o", blocker / "o.mkv"], msg_under),
    ]
    for command, args, message in cases:
        assert error_line(cli(*args), 7, command) == message, args
    assert listing(tmp_path) == ["a file"]          # no temporary file left behind


def test_bad_inputs_of_the_other_commands(cap, body, tmp_path):
    P, B = cap["poses"], cap["body"]
    lines = open(P, encoding="utf-8").read().splitlines(keepends=True)
    broken = write(tmp_path, "broken.jsonl", "".join(lines[:2]) + "{not json\n" + "".join(lines[3:]))
    cut = write(tmp_path, "cut.jsonl", lines[0][:300])
    obj = json.loads(lines[0])
    obj["parts"]["abdomen"]["t_world_part"][0] = float("nan")
    nan = write(tmp_path, "nan.jsonl", json.dumps(obj) + "\n")
    missing = json.loads(lines[0])
    del missing["parts"]["shin_r"]
    missing = write(tmp_path, "missing.jsonl", json.dumps(missing) + "\n")
    names = ", ".join(body.names)
    data = open(cap["videos"][0], "rb").read()
    cut_video = tmp_path / "cut.avi"
    cut_video.write_bytes(data[: len(data) // 2])
    bad_json = "line 3: not valid JSON (Expecting property name enclosed in double quotes)"
    out = tmp_path / "outputs"
    cases = [
        ("export", 3, ["export", "bvh", broken, "--body", B, "--fps", "30", "-o", out / "x.bvh"],
         f"{broken}: {bad_json}"),
        ("export", 3, ["export", "trc", missing, "--body", B, "--fps", "30", "-o", out / "x.trc"],
         f"{missing}: frame 0: part 'shin_r' missing (the body has {names})"),
        ("export", 3, ["export", "csv", cut, "--body", B, "--fps", "30", "-o", out / "x.csv"],
         f"{cut}: no frames to export"),
        ("evaluate", 3, ["evaluate", cut, cap["truth"], "--body", B], f"{cut}: no complete pose line in the file"),
        ("evaluate", 3, ["evaluate", P, broken, "--body", B], f"{broken}: {bad_json}"),
        ("plot", 3, ["plot", nan, "--body", B, "-o", out / "x.png"],
         f"{nan}: line 1: parts.abdomen.t_world_part: NaN or inf"),
        ("overlay", 4, ["overlay", cap["rig"], str(cut_video), P, "--body", B, "-o", out / "x.mkv"], None),
        ("overlay", 3, ["overlay", cap["rig"], *cap["videos"], missing, "--body", B, "-o", out / "y.mkv"],
         f"{missing}: frame 0: part 'shin_r' missing (the body has {names})"),
    ]
    for command, code, args, message in cases:
        msg = error_line(cli(*args), code, command)
        if message is not None:
            assert msg == message, args
        else:
            assert msg.startswith(f"{cut_video}: ends early at frame ")
    assert not out.exists() or listing(out) == []


def test_non_finite_numbers_on_the_command_line(cap, tmp_path):
    P, B = cap["poses"], cap["body"]
    out = tmp_path / "x"
    assert usage_error(cli("export", "bvh", P, "--body", B, "--fps", "inf", "-o", out)) == \
        "Invalid value for --fps: expected a positive finite number, got inf"
    assert usage_error(cli("plot", P, "--body", B, "--fps", "nan", "-o", out)) == \
        "Invalid value for --fps: expected a positive finite number, got nan"
    assert usage_error(cli("evaluate", P, cap["truth"], "--body", B, "--threshold", "nan")) == \
        "Invalid value for --threshold: expected a positive distance (m), got nan"
    assert usage_error(cli("overlay", cap["rig"], *cap["videos"], P, "--body", B, "-o", out, "--alpha", "nan")) == \
        "Invalid value for --alpha: expected a number from 0 to 1, got nan"
    fit = ["fit-init", cap["rig"], *cap["videos"], "--body", B, "-o", out]
    if "fit-init" in main.commands:
        assert usage_error(cli(*fit, "--heading", "nan")) == \
            "Invalid value for --heading: expected a finite angle in degrees, got nan"
        assert usage_error(cli(*fit, "--edges", "inf")) == "Invalid value for --edges: expected a finite weight, got inf"
    if "simulate" in main.commands:
        sim = ["simulate", "--frames", "2", "--size", "32x24", "--calibration", "none", "-o", out]
        assert usage_error(cli(*sim, "--height", "nan")) == "Invalid value for --height: expected a number, got nan"
        assert usage_error(cli(*sim, "--dist", "0.1,nan")) == \
            "Invalid value for --dist: expected finite coefficients, got '0.1,nan'"
    assert not out.exists()


def test_fit_init_bad_inputs(cap, tmp_path):
    out = tmp_path / "o" / "init.jsonl"
    args = ["fit-init", cap["rig"], *cap["videos"], "--body", cap["body"], "-o", out]
    bad_rig = write(tmp_path, "rig.yaml", "fps: [30\n")
    res = cli("fit-init", bad_rig, *cap["videos"], "--body", cap["body"], "-o", out)
    assert error_line(res, 3, "fit-init").startswith("rig.yaml: malformed YAML")
    garbage = tmp_path / "g.avi"
    garbage.write_bytes(b"\0" * 1000)
    res = cli("fit-init", cap["rig"], garbage, "--body", cap["body"], "-o", out)
    assert error_line(res, 4, "fit-init") == f"{garbage}: cannot open as a video (unknown format or codec, or damaged)"
    res = cli(*args, "--frame", "999")
    assert error_line(res, 4, "fit-init").startswith(f"{cap['videos'][0]}: start frame 999 is past the end")
    guess = write(tmp_path, "guess.yaml", "at: [0, .nan]\n")
    res = cli(*args, "--guess", guess)
    assert error_line(res, 3, "fit-init") == "guess.yaml: at: expected finite numbers, got NaN or inf"
    assert not out.parent.exists()


def test_calibrate_bad_inputs(cap, tmp_path):
    out = tmp_path / "o" / "rig.yaml"
    board = "kind: chessboard\ninner_corners: [9, 6]\n"
    cases = [
        (3, write(tmp_path, "nan.yaml", board + "square: .nan\n"), cap["videos"],
         "nan.yaml: square: expected a finite number, got nan"),
        (3, write(tmp_path, "bad.yaml", "kind: [chess\n"), cap["videos"],
         "bad.yaml: malformed YAML: line 2, column 1: expected ',' or ']', but got '<stream end>'"),
        (6, write(tmp_path, "board.yaml", board + "square: 0.04\n"), cap["videos"],
         f"{cap['videos'][0]}: target (chessboard 9x6 inner corners, 40 mm squares) never found in any camera "
         f"({N_FRAMES} frames)"),
    ]
    for code, target, videos, message in cases:
        res = cli("calibrate", cap["rig"], *videos, "--target", target, "-o", out)
        assert error_line(res, code, "calibrate") == message
    assert not out.parent.exists()


def test_every_command_has_help_and_rejects_unknown_options():
    for name in main.commands:
        res = CliRunner().invoke(main, [name, "--help"])
        assert res.exit_code == 0 and "Usage:" in res.output, name
        res = CliRunner().invoke(main, [name, "--no-such-option"])
        assert res.exit_code == 2 and "No such option" in res.output, name


def test_a_process_shows_one_line_and_debug_shows_the_traceback(tmp_path):
    bad = write(tmp_path, "rig.yaml", "fps: 30\nlayout: {kind: triangle}\ncameras: {}\n")
    base = [sys.executable, "-m", "mvtrack"]
    args = ["track", bad, "v.avi", "--body", "b.yaml", "--init", "i.jsonl", "-o", str(tmp_path / "p.jsonl")]
    p = subprocess.run(base + args, capture_output=True, text=True, timeout=120)
    assert p.returncode == 3
    assert p.stderr.splitlines() == ["mvtrack track: error: rig.yaml: layout.kind: expected one of quad, separate, "
                                     "got 'triangle'"]
    p = subprocess.run(base + ["--debug"] + args, capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and "Traceback" in p.stderr and "ConfigError" in p.stderr
    assert listing(tmp_path) == ["rig.yaml"]


# ---------------------------------------------------------------------------
# faults inside a capture: flagged frames


def _statuses(path):
    return [(f.frame, f.status, f.extra.get("flags", [])) for f in read_poses(path, strict=True)]


def test_a_camera_that_goes_black(cap, body, tmp_path):
    """cam2 black for frames 6-10: left out of those frame pairs, flagged, tracking goes on."""
    def black(i, views):
        if 6 <= i <= 10:
            views[1][:] = 0
        return views

    c = synth_capture(tmp_path / "black camera", N_FRAMES, edit=black)
    out = tmp_path / "poses.jsonl"
    assert cli(*track_args(c, out)).exit_code == 0
    rows = _statuses(out)
    assert all(s == "ok" for _, s, _ in rows)
    assert [f for f, _, fl in rows if "blank:cam2" in fl] == list(range(6, 12))
    truth = read_poses(c["truth"])
    err = evaluate(body, read_poses(out), truth).summary()["joint_mean_mm"]
    clean = evaluate(body, read_poses(cap["poses"]), read_poses(cap["truth"])).summary()["joint_mean_mm"]
    assert err < 1.5 * clean + 5.0


def test_a_stalled_camera_and_a_repeated_frame(tmp_path):
    """A view that stops changing is left out (frozen:cam3); a whole repeated frame is flagged."""
    c = synth_capture(tmp_path / "stall", N_FRAMES, truth=False)
    from mvtrack.bench.memory import textured_views
    from mvtrack.render import Renderer
    from mvtrack.rig import load_rig
    from mvtrack.trackrun import track

    body = load_default_body()
    rig = load_rig(c["rig"])
    rend = Renderer(body, rig.cameras, backend="numba")
    views = [textured_views(rend, rig.cameras, T) for T in c["T"]]
    for i in range(5, 9):
        views[i][2] = views[4][2]              # cam3 repeats frame 4
    views[12] = [v.copy() for v in views[11]]  # the whole frame 12 repeats frame 11
    frames = []

    class Sink:
        def write(self, f):
            frames.append(f)

    track(rig, body, views, c["T"][0], sink=Sink())
    flagged = {f.frame: f.extra.get("flags", []) for f in frames}
    assert [k for k, fl in flagged.items() if "frozen:cam3" in fl] == [5, 6, 7, 8]
    # the pair after the stall still has the stale image of frame 4 as its reference
    assert [k for k, fl in flagged.items() if "stale:cam3" in fl] == [9]
    assert [k for k, fl in flagged.items() if "duplicate_frame" in fl] == [12]
    assert all(f.status == "ok" for f in frames)


def test_a_part_no_camera_sees(body, tmp_path):
    """Cameras zoomed on the trunk: the head is in no view; it keeps its pose, every frame says so."""
    from dataclasses import replace

    cams = ring_cameras(n=2, size=(160, 120), target=(0.0, 0.0, 0.7))
    cams = [replace(c, K=np.array([[400.0, 0, 79.5], [0, 400.0, 59.5], [0, 0, 1]])) for c in cams]
    c = synth_capture(tmp_path / "zoomed", 20, cameras=cams, layout="separate")
    out = tmp_path / "poses.jsonl"
    assert cli(*track_args(c, out)).exit_code == 0
    frames = read_poses(out)
    assert all("unseen:head" in f.extra["flags"] for f in frames[1:])
    assert all(f.status == "ok" for f in frames)
    head = body.index["head"]
    R0 = pose_from_world(body, frames[0].T_array(body)).R_local[head]
    for f in frames:
        R = pose_from_world(body, f.T_array(body)).R_local[head]
        assert np.all(np.isfinite(R)) and np.abs(R - R0).max() < 1e-6


def test_garbage_frames_lose_the_track_until_the_end(tmp_path):
    """Noise frames 8-9: lost there, and every later frame stays lost (no silently wrong ok)."""
    rng = np.random.default_rng(2)

    def noise(i, views):
        return [rng.integers(0, 256, v.shape, dtype=np.uint8) for v in views] if i in (8, 9) else views

    c = synth_capture(tmp_path / "noise", 20, edit=noise, truth=False)
    out = tmp_path / "poses.jsonl"
    assert cli(*track_args(c, out)).exit_code == 0
    rows = _statuses(out)
    assert all(s == "ok" for _, s, _ in rows[:8])
    assert rows[8][1] in ("lost", "diverged") and {"residual_high", "pose_jump"} & set(rows[8][2])
    assert all(s != "ok" for _, s, _ in rows[8:])
    # each says why: a loss carried on, or a re-fit that did not bring the silhouettes back
    assert all({"after_loss", "refit_failed"} & set(fl) for _, s, fl in rows[11:] if s == "lost")


def test_pose_jump(body):
    a = apply_increment(body, rest_pose(body), np.full(body.layout.n, 0.1))
    fps = 30.0
    step = np.zeros(body.layout.n)
    step[0] = 0.9 * MAX_ROOT_SPEED / fps
    assert not pose_jump(a, apply_increment(body, a, step), fps)
    step[0] = 1.1 * MAX_ROOT_SPEED / fps
    assert pose_jump(a, apply_increment(body, a, step), fps)
    j = body.index["forearm_r"]
    for f, jump in ((0.9, False), (1.1, True)):
        R = a.R_local.copy()
        R[j] = R[j] @ exp_so3(np.array([f * MAX_ROTATION_SPEED / fps, 0.0, 0.0]))
        assert pose_jump(a, Pose(R, a.t_root), fps) is jump


# ---------------------------------------------------------------------------
# property tests of the readers (extending tests/test_schema_property.py)


def _pose_lines(body, n=4, seed=0) -> list[str]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        pose = apply_increment(body, rest_pose(body), rng.normal(0, 0.4, body.layout.n))
        from mvtrack.kinematics import forward_kinematics

        out.append(PoseFrame.from_T(i, i / 30, "ok", body, forward_kinematics(body, pose),
                                    {"residual": 1.5, "flags": []}).to_json() + "\n")
    return out


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.integers(min_value=0, max_value=10**6))
def test_a_pose_file_cut_anywhere_reads_as_its_complete_lines(body, tmp_path, cut):
    lines = _pose_lines(body)
    text = "".join(lines)
    cut = cut % (len(text) + 1)
    path = tmp_path / "cut.jsonl"
    path.write_text(text[:cut])
    reader = PoseReader(path)
    got = list(reader)
    n_full = text[:cut].count("\n")
    rest = text[:cut][len("".join(lines[:n_full])):]
    complete_tail = rest == lines[n_full][:-1] if n_full < len(lines) else False
    assert len(got) == n_full + complete_tail
    assert [f.frame for f in got] == list(range(len(got)))
    assert (reader.partial is not None) == (bool(rest.strip()) and not complete_tail)
    assert truncate_to_complete(path) == n_full
    assert path.read_text() == "".join(lines[:n_full])


@settings(max_examples=150, deadline=None)
@given(pos=st.integers(min_value=0, max_value=10**6), char=st.sampled_from(list("0-.e[]{}\",:x \n\tN")))
def test_a_mutated_pose_line_parses_or_is_one_named_error(pos, char):
    line = _POSE_LINE
    pos %= len(line)
    bad = line[:pos] + char + line[pos + 1:]
    try:
        f = parse_pose_line(bad, "p.jsonl", 7)
    except MvtrackError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("p.jsonl: line 7: ")
    else:
        assert all(np.all(np.isfinite(T)) for T in f.parts.values())


@settings(max_examples=150, deadline=None)
@given(pos=st.integers(min_value=0, max_value=10**6),
       text=st.sampled_from([".nan", ".inf", "-.inf", "1e999", "[", "]", ":", "-", "x", "\n", "  ", "{}", "null"]))
def test_a_mutated_rig_parses_or_is_one_named_error(pos, text):
    src = _RIG_TEXT
    pos %= len(src)
    bad = src[:pos] + text + src[pos + 1:]
    try:
        rig = parse_rig(bad, "rig.yaml")
    except MvtrackError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("rig.yaml: ")
    else:
        for c in rig.cameras:
            assert np.all(np.isfinite(c.K)) and np.all(np.isfinite(c.t_world_cam))
            np.testing.assert_allclose(c.R_world_cam.T @ c.R_world_cam, np.eye(3), atol=1e-3)


_POSE_LINE = _pose_lines(load_default_body(), n=1)[0].rstrip("\n")
_RIG_TEXT = """fps: 30.0
layout: {kind: quad, tiles: [cam1, cam2, null, null]}
cameras:
  cam1:
    size: [160, 120]
    K: [[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]]
    dist: [0.01, 0, 0, 0, 0]
    R_world_cam: [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
    t_world_cam: [-3.5, 0.0, 1.2]
  cam2:
    size: [160, 120]
    K: [[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]]
    R_world_cam: [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]
    t_world_cam: [0.0, -3.5, 1.2]
"""
