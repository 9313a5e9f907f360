import io
import json

import numpy as np
import pytest

from mvtrack.errors import PoseFileError
from mvtrack.kinematics import apply_increment, forward_kinematics, rest_pose
from mvtrack.posefile import (PoseFrame, PoseReader, PoseWriter, parse_pose_line, read_poses,
                              read_single_pose, truncate_to_complete, write_poses)


def _frames(body, rng, n=5):
    out = []
    for i in range(n):
        T = forward_kinematics(body, apply_increment(body, rest_pose(body), rng.normal(0, 0.3, body.layout.n)))
        out.append(PoseFrame.from_T(i, i / 30.0, "ok" if i != 2 else "lost", body, T, {"residual": 0.5 * i}))
    return out


def test_roundtrip(body, rng, tmp_path):
    frames = _frames(body, rng)
    write_poses(frames, tmp_path / "p.jsonl")
    back = read_poses(tmp_path / "p.jsonl")
    assert [f.frame for f in back] == [0, 1, 2, 3, 4]
    assert [f.status for f in back] == ["ok", "ok", "lost", "ok", "ok"]
    for a, b in zip(frames, back):
        np.testing.assert_allclose(a.T_array(body), b.T_array(body), atol=1e-9)
        assert b.extra == {"residual": a.extra["residual"]}
        assert b.time == pytest.approx(a.time)


def test_contract_line_format(body):
    T = forward_kinematics(body, rest_pose(body))
    obj = json.loads(PoseFrame.from_T(0, 0.0, "ok", body, T).to_json())
    assert set(obj) == {"frame", "time", "status", "parts"}
    assert set(obj["parts"]) == set(body.names)
    assert obj["parts"]["abdomen"] == {"R_world_part": np.eye(3).tolist(), "t_world_part": [0.0, 0.0, 1.02]}


def test_unknown_keys_ignored_and_kept():
    line = ('{"frame": 3, "time": 0.1, "status": "ok", "weird": [1, 2], "parts": {"a": '
            '{"R_world_part": [[1,0,0],[0,1,0],[0,0,1]], "t_world_part": [0,0,1]}}}')
    f = parse_pose_line(line)
    assert f.frame == 3 and f.extra == {"weird": [1, 2]}
    assert json.loads(f.to_json())["weird"] == [1, 2]


def test_partial_last_line_is_reported(body, rng, tmp_path, caplog):
    frames = _frames(body, rng, 3)
    write_poses(frames, tmp_path / "p.jsonl")
    data = (tmp_path / "p.jsonl").read_bytes()
    (tmp_path / "cut.jsonl").write_bytes(data[:-200])
    reader = PoseReader(tmp_path / "cut.jsonl")
    got = list(reader)
    assert len(got) == 2 and reader.partial is not None
    assert "incomplete last line" in caplog.text
    with pytest.raises(PoseFileError, match=r"cut.jsonl: line 3: incomplete last line"):
        read_poses(tmp_path / "cut.jsonl", strict=True)
    assert truncate_to_complete(tmp_path / "cut.jsonl") == 2
    assert (tmp_path / "cut.jsonl").read_bytes().endswith(b"\n")


def test_writer_streams_and_appends(body, rng, tmp_path):
    frames = _frames(body, rng, 4)
    with PoseWriter(tmp_path / "s.jsonl") as w:
        w.write(frames[0])
        w.write(frames[1])
        assert len(read_poses(tmp_path / "s.jsonl")) == 2  # visible line by line
    with PoseWriter(tmp_path / "s.jsonl", append=True) as w:
        w.write(frames[2])
    assert [f.frame for f in read_poses(tmp_path / "s.jsonl")] == [0, 1, 2]
    buf = io.StringIO()
    PoseWriter(buf).write(frames[3])
    assert parse_pose_line(buf.getvalue().strip()).frame == 3


def test_an_error_before_the_first_line_leaves_no_empty_file(body, rng, tmp_path):
    """An error while setting up (bad input found after the output was opened) removes the empty new
    file; lines already written, and a file being appended to, stay."""
    frames = _frames(body, rng, 2)
    with pytest.raises(ValueError):
        with PoseWriter(tmp_path / "e.jsonl"):
            raise ValueError("bad input")
    assert not (tmp_path / "e.jsonl").exists()
    with pytest.raises(ValueError):
        with PoseWriter(tmp_path / "one.jsonl") as w:
            w.write(frames[0])
            raise ValueError("bad input")
    assert [f.frame for f in read_poses(tmp_path / "one.jsonl")] == [0]
    with pytest.raises(ValueError):
        with PoseWriter(tmp_path / "one.jsonl", append=True):
            raise ValueError("bad input")
    assert [f.frame for f in read_poses(tmp_path / "one.jsonl")] == [0]


def test_missing_part_named(body, rng):
    f = _frames(body, rng, 1)[0]
    del f.parts["head"]
    with pytest.raises(PoseFileError, match=r"init.jsonl: frame 0: part 'head' missing"):
        f.T_array(body, "init.jsonl")


@pytest.mark.parametrize("line, message", [
    ("{not json", "p.jsonl: line 1: not valid JSON"),
    ("[1, 2]", "p.jsonl: line 1: expected a JSON object"),
    ('{"parts": {}}', "p.jsonl: line 1: missing key 'frame'"),
    ('{"frame": -1, "parts": {}}', "p.jsonl: line 1: frame: expected a non-negative integer"),
    ('{"frame": 0, "parts": {}}', "p.jsonl: line 1: parts: expected a non-empty mapping"),
    ('{"frame": 0, "parts": {"a": {"R_world_part": [[1,0,0],[0,1,0]], "t_world_part": [0,0,0]}}}',
     "p.jsonl: line 1: parts.a.R_world_part: expected 3x3, got 2x3"),
    ('{"frame": 0, "parts": {"a": {"R_world_part": [[2,0,0],[0,1,0],[0,0,1]], "t_world_part": [0,0,0]}}}',
     "p.jsonl: line 1: parts.a.R_world_part: not a rotation matrix"),
    ('{"frame": 0, "parts": {"a": {"R_world_part": [[1,0,0],[0,1,0],[0,0,1]], "t_world_part": [0,NaN,0]}}}',
     "p.jsonl: line 1: parts.a.t_world_part: NaN or inf"),
    ('{"frame": 0, "time": "x", "parts": {"a": {}}}', "p.jsonl: line 1: time: expected a finite number"),
])
def test_bad_lines(line, message):
    with pytest.raises(PoseFileError) as exc:
        parse_pose_line(line, "p.jsonl", 1)
    assert str(exc.value).startswith(message), str(exc.value)


def test_read_single_pose(body, rng, tmp_path):
    write_poses(_frames(body, rng, 3), tmp_path / "p.jsonl")
    assert read_single_pose(tmp_path / "p.jsonl").frame == 0
    assert read_single_pose(tmp_path / "p.jsonl", frame=2).frame == 2
    with pytest.raises(PoseFileError, match="no frame 7"):
        read_single_pose(tmp_path / "p.jsonl", frame=7)
    with pytest.raises(PoseFileError, match="file not found"):
        read_single_pose(tmp_path / "none.jsonl")
