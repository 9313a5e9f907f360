"""``mvtrack track --resume``: a run killed mid-way and resumed equals an uninterrupted run.

The determinism the tracker must have (see :mod:`mvtrack.resume`): everything
carried from frame to frame is what the output file holds, so the frames
appended after a resume are *bit-identical* to an uninterrupted run's (every
key of every line but the wall-clock ``timings``).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from mvtrack.bench.memory import synth_capture
from mvtrack.cli import main
from mvtrack.posefile import PoseFrame, PoseReader, parse_pose_line
from mvtrack.kinematics import forward_kinematics, rest_pose
from mvtrack.resume import as_written, load_state

N_FRAMES = 60
#: Lines the killed run must have written before it is killed (of N_FRAMES).
KILL_AFTER = 10
PROCESS_TIMEOUT_S = 120


@pytest.fixture(scope="module")
def cap(tmp_path_factory):
    folder = tmp_path_factory.mktemp("resume") / "a capture folder"
    return synth_capture(folder, N_FRAMES, truth=False)


def track_args(cap, out, *extra):
    return ["track", cap["rig"], *cap["videos"], "--body", cap["body"], "--init", cap["init"], "-o", str(out),
            *extra]


def lines_of(path) -> list[dict]:
    """The JSON objects of a pose file, without the wall-clock timings."""
    out = []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            obj = json.loads(line)
            obj.pop("timings", None)
            out.append(obj)
    return out


def count_lines(path) -> int:
    try:
        with open(path, "rb") as fh:
            return fh.read().count(b"\n")
    except FileNotFoundError:
        return 0


def _default_sigint():
    # a test run started in the background (`make test &`) inherits an ignored SIGINT, and Python
    # keeps it ignored: give the child the default disposition, as a terminal's command has
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_track(cap, out, *extra):
    return subprocess.Popen([sys.executable, "-m", "mvtrack", "-q", *track_args(cap, out, *extra)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_sigint)


def interrupt_after(proc, out, n_lines: int, sig) -> tuple[int, str]:
    """Send ``sig`` once ``out`` has ``n_lines`` complete lines; (exit code, stderr)."""
    deadline = time.monotonic() + PROCESS_TIMEOUT_S
    while count_lines(out) < n_lines:
        assert proc.poll() is None, f"track ended before it could be interrupted: {proc.stderr.read()}"
        assert time.monotonic() < deadline
        time.sleep(0.001)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=PROCESS_TIMEOUT_S)
    return proc.returncode, err


@pytest.fixture(scope="module")
def full(cap, tmp_path_factory):
    """The uninterrupted run (a process of its own, like the killed one)."""
    out = tmp_path_factory.mktemp("full") / "full run.jsonl"
    proc = start_track(cap, out)
    _, err = proc.communicate(timeout=PROCESS_TIMEOUT_S)
    assert proc.returncode == 0, err
    rows = lines_of(out)
    assert len(rows) == N_FRAMES and [r["frame"] for r in rows] == list(range(N_FRAMES))
    assert all(r["status"] in ("ok", "degraded") for r in rows)   # nothing lost (degraded: tracked on)
    return out, rows


def test_sigkill_mid_run_then_resume_equals_uninterrupted_run(cap, full, tmp_path):
    out = tmp_path / "killed run.jsonl"
    rc, _ = interrupt_after(start_track(cap, out), out, KILL_AFTER, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    # what a kill leaves is a valid prefix of the result (the streamed lines are flushed)
    kept = list(PoseReader(out))
    assert KILL_AFTER <= len(kept) < N_FRAMES
    assert [f.frame for f in kept] == list(range(len(kept)))
    assert lines_of(out)[:len(kept)] == full[1][:len(kept)]
    # and a write cut by the kill: a partial line at the end
    next_line = open(full[0], encoding="utf-8").read().splitlines()[len(kept)]
    with open(out, "a", encoding="utf-8") as fh:
        fh.write(next_line[:150])
    proc = start_track(cap, out, "--resume")
    _, err = proc.communicate(timeout=PROCESS_TIMEOUT_S)
    assert proc.returncode == 0, err
    assert "removed a cut-off last line" in err
    assert lines_of(out) == full[1]           # bit-identical poses, statuses, residuals, flags


def test_ctrl_c_then_resume(cap, full, tmp_path):
    out = tmp_path / "interrupted.jsonl"
    rc, err = interrupt_after(start_track(cap, out), out, KILL_AFTER, signal.SIGINT)
    assert rc == 130 and err.strip().splitlines()[-1] == "mvtrack track: interrupted"
    n = len(list(PoseReader(out, strict=True)))   # complete lines only, closed cleanly
    assert KILL_AFTER <= n < N_FRAMES
    res = CliRunner().invoke(main, ["-q", *track_args(cap, out, "--resume")])
    assert res.exit_code == 0, res.output
    assert lines_of(out) == full[1]


def test_resume_extends_a_shorter_run_and_leaves_a_complete_one_alone(cap, full, tmp_path):
    out = tmp_path / "poses.jsonl"
    runner = CliRunner()
    res = runner.invoke(main, ["-q", *track_args(cap, out, "--frames", "12")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(main, ["-q", *track_args(cap, out, "--resume", "--frames", "12")])
    assert res.exit_code == 0 and count_lines(out) == 12     # already complete: nothing appended
    # stop right after the first frame written degraded, if any (the resumed run continues from a written
    # status that is not the tracker's own)
    k = next((i + 1 for i, r in enumerate(full[1]) if r["status"] == "degraded"), 30)
    res = runner.invoke(main, ["-q", *track_args(cap, out, "--resume", "--frames", str(k))])
    assert res.exit_code == 0, res.output
    assert lines_of(out) == full[1][:k]
    res = runner.invoke(main, ["-q", *track_args(cap, out, "--resume")])
    assert res.exit_code == 0, res.output
    assert lines_of(out) == full[1]
    before = out.read_bytes()
    res = runner.invoke(main, ["-q", *track_args(cap, out, "--resume")])
    assert res.exit_code == 0 and out.read_bytes() == before


def test_resume_without_an_output_tracks_from_the_start(cap, full, tmp_path):
    out = tmp_path / "new" / "poses.jsonl"
    res = CliRunner().invoke(main, ["-q", *track_args(cap, out, "--resume", "--frames", "8")])
    assert res.exit_code == 0, res.output
    assert lines_of(out) == full[1][:8]


def one_error_line(res) -> str:
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    return lines[0]


def test_resume_refuses_an_output_of_another_run(cap, full, tmp_path):
    runner = CliRunner()
    other = tmp_path / "other start.jsonl"
    rows = open(full[0], encoding="utf-8").read().splitlines(keepends=True)
    other.write_text("".join(rows[5:9]))
    res = runner.invoke(main, ["-q", *track_args(cap, other, "--resume")])
    assert res.exit_code == 3
    assert one_error_line(res) == (f"mvtrack track: error: {other}: cannot resume: first frame is frame 5, "
                                   "expected frame 0 (an output of track --start 0?)")
    assert other.read_text() == "".join(rows[5:9])
    gap = tmp_path / "gap.jsonl"
    gap.write_text("".join(rows[:3] + rows[4:6]))
    res = runner.invoke(main, ["-q", *track_args(cap, gap, "--resume")])
    assert res.exit_code == 3 and "cannot resume: line 4 is frame 4, expected frame 3" in one_error_line(res)
    moved = tmp_path / "moved.jsonl"
    f0 = parse_pose_line(rows[0])
    for T in f0.parts.values():
        T[:3, 3] += [0.05, 0, 0]
    moved.write_text(f0.to_json() + "\n" + "".join(rows[1:4]))
    res = runner.invoke(main, ["-q", *track_args(cap, moved, "--resume")])
    assert res.exit_code == 3
    assert one_error_line(res) == (f"mvtrack track: error: {moved}: cannot resume: its first frame is not the "
                                   "initial pose given by --init (an output of another run?)")
    res = runner.invoke(main, ["-q", *track_args(cap, "-", "--resume")])
    assert res.exit_code == 2 and "--resume continues an output file" in res.output


def test_resume_keeps_the_loss_state(tmp_path):
    """Frames after a loss stay lost across a resume (the state is the last written status)."""
    rng = np.random.default_rng(5)

    def noise(i, views):
        return [rng.integers(0, 256, v.shape, dtype=np.uint8) for v in views] if 10 <= i < 12 else views

    cap = synth_capture(tmp_path / "noisy", 24, edit=noise, truth=False)
    runner = CliRunner()
    # without re-fits the loss is carried by the last status alone (after_loss) ...
    whole, part = tmp_path / "whole.jsonl", tmp_path / "part.jsonl"
    assert runner.invoke(main, ["-q", *track_args(cap, whole, "--no-refit")]).exit_code == 0
    rows = lines_of(whole)
    assert all(r["status"] == "ok" for r in rows[:10])
    assert all(r["status"] != "ok" for r in rows[10:])
    assert all("after_loss" in r.get("flags", []) for r in rows[10:] if r["status"] == "lost"
               and not {"residual_high", "few_equations"} & set(r.get("flags", [])))
    assert sum("after_loss" in r.get("flags", []) for r in rows) >= 5
    part.write_text("".join(open(whole, encoding="utf-8").read().splitlines(keepends=True)[:15]))
    assert load_state(part, _body(), 0).lost
    assert runner.invoke(main, ["-q", *track_args(cap, part, "--resume", "--no-refit")]).exit_code == 0
    assert lines_of(part) == rows
    # ... with them (the default) also by the re-fit policy's records: not ok until a re-fit recovers
    # the track (after the resume point here), and the same
    whole, part = tmp_path / "whole_refit.jsonl", tmp_path / "part_refit.jsonl"
    assert runner.invoke(main, ["-q", *track_args(cap, whole)]).exit_code == 0
    rows = lines_of(whole)
    assert all(r["status"] == "ok" for r in rows[:10])
    back = next((k for k in range(10, len(rows)) if rows[k]["status"] == "ok"), len(rows))
    assert back > 15 and (back == len(rows) or "recovered" in rows[back]["flags"])
    # (a frame during the loss whose own solve diverges is written diverged with its reason: an
    # ill-conditioned one neither starts nor ends the loss, a jump goes on with it)
    assert all({"after_loss", "refit_failed", "residual_high", "few_equations"} & set(r.get("flags", []))
               or (r["status"] == "diverged" and {"ill_conditioned", "pose_jump", "residual_grew"} & set(r["flags"]))
               for r in rows[10:back])
    assert all(r["status"] != "ok" for r in rows[10:back])
    part.write_text("".join(open(whole, encoding="utf-8").read().splitlines(keepends=True)[:15]))
    assert load_state(part, _body(), 0).lost
    assert runner.invoke(main, ["-q", *track_args(cap, part, "--resume")]).exit_code == 0
    assert lines_of(part) == rows


def test_resume_right_after_a_stalled_camera(tmp_path):
    """The view frozen in the last kept frame is stale in the first resumed pair, as uninterrupted."""
    held = {}

    def stall(i, views):
        if i == 4:
            held["v"] = views[2].copy()
        if 5 <= i <= 8:
            views[2] = held["v"]
        return views

    cap = synth_capture(tmp_path / "stalled", 14, edit=stall, truth=False)
    runner = CliRunner()
    whole, part = tmp_path / "whole.jsonl", tmp_path / "part.jsonl"
    assert runner.invoke(main, ["-q", *track_args(cap, whole)]).exit_code == 0
    rows = lines_of(whole)
    assert "frozen:cam3" in rows[8]["flags"] and "stale:cam3" in rows[9]["flags"]
    part.write_text("".join(open(whole, encoding="utf-8").read().splitlines(keepends=True)[:9]))
    assert runner.invoke(main, ["-q", *track_args(cap, part, "--resume")]).exit_code == 0
    assert lines_of(part) == rows


def _body():
    from mvtrack.body import load_default_body

    return load_default_body()


rotvecs = st.lists(st.floats(-4.0, 4.0, allow_nan=False), min_size=3, max_size=3)


@settings(max_examples=40, deadline=None)
@given(w=st.lists(rotvecs, min_size=12, max_size=12), t=rotvecs,
       scale=st.sampled_from([1e-12, 1e-6, 1.0, 1e3]))
def test_as_written_is_what_the_reader_gives_back(w, t, scale):
    """The tracker continues from exactly the transforms a resumed run reads back."""
    from mvtrack.kinematics import Pose, forward_kinematics
    from mvtrack.rotations import exp_so3

    body = _body()
    pose = Pose(np.stack([exp_so3(np.array(v)) for v in w]), np.array(t) * scale)
    T = forward_kinematics(body, pose)
    back = parse_pose_line(PoseFrame.from_T(3, 0.1, "ok", body, T).to_json()).T_array(body)
    assert np.array_equal(as_written(T), back)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_ctrl_c_that_python_drops_still_stops_the_command():
    """Python drops a KeyboardInterrupt raised in a finaliser; the flag the handler also sets makes the
    next check_interrupt raise it (the track loop checks once a frame); the handler is the command's only."""
    import signal

    from mvtrack import cli

    outer = signal.signal(signal.SIGINT, signal.default_int_handler)   # as in a terminal (see _default_sigint)
    before = signal.getsignal(signal.SIGINT)
    seen = {}

    @cli.guard("probe")
    def probe():
        seen["handler"] = signal.getsignal(signal.SIGINT)

        class Finaliser:
            def __del__(self):
                signal.raise_signal(signal.SIGINT)   # the exception is lost here ("ignored in __del__")

        Finaliser()
        cli.check_interrupt()
        seen["not reached"] = True

    try:
        with pytest.raises(SystemExit) as exc:
            probe()
    finally:
        restored = signal.signal(signal.SIGINT, outer)
    assert restored is before
    assert exc.value.code == 130 and "not reached" not in seen
    assert seen["handler"] is not before


def test_an_ill_conditioned_frame_neither_starts_nor_ends_a_loss():
    from mvtrack.tracker import STATUS_DIVERGED, STATUS_LOST, next_loss_state

    ill = ["ill_conditioned", "step_clamped"]
    assert not next_loss_state(False, STATUS_DIVERGED, ill)      # starts none ...
    assert next_loss_state(True, STATUS_DIVERGED, ill)           # ... ends none (only an ok frame does)
    assert next_loss_state(False, STATUS_DIVERGED, ill + ["residual_grew"])
    assert next_loss_state(False, STATUS_LOST, ["residual_high"])
    assert not next_loss_state(True, "ok", ["recovered", "refit"])
    assert not next_loss_state(True, "degraded", ["recovered", "silhouette_mismatch"])   # ok to the policy


def test_the_resumed_loss_state_goes_back_through_ill_conditioned_frames(tmp_path):
    """load_state follows the loss over the lines: lost, then ill-conditioned frames, is still lost."""
    from mvtrack.posefile import PoseWriter

    body = _body()
    T = forward_kinematics(body, rest_pose(body))
    path = tmp_path / "p.jsonl"
    rows = [("ok", [], True), ("ok", [], False), ("lost", ["residual_high"], False),
            ("diverged", ["ill_conditioned"], False), ("diverged", ["ill_conditioned"], False)]
    with PoseWriter(path) as w:
        for k, (st, fl, init) in enumerate(rows):
            w.write(PoseFrame.from_T(k, k / 30.0, st, body, T, {"residual": 1.0, "flags": fl, "init": init}))
    assert load_state(path, body, 0).lost
    path.write_text("".join(open(path, encoding="utf-8").read().splitlines(keepends=True)[:2]))
    assert not load_state(path, body, 0).lost


@pytest.mark.parametrize("case", ["inside", "last"])
def test_track_template_resumes_exactly(cap, tmp_path, case):
    """``--template`` cut short and resumed gives the lines of an uninterrupted run: the resumed run
    registers the templates again from the frame the interrupted one had them from (the last frame
    that asked for them: a recovery, an accepted re-fit, a refresh), at its written pose. The cuts
    come from the whole run: just after a refresh (the last kept frame asked for them itself), and
    two frames later (templates from a frame inside the kept part)."""
    whole, out = tmp_path / "whole.jsonl", tmp_path / "part.jsonl"
    assert runner_ok(track_args(cap, whole, "--template"))
    rows = lines_of(whole)
    refresh = [k for k, r in enumerate(rows[:-3]) if k >= 10 and r["terms"].get("template_refresh")]
    assert refresh, "the run has no template refresh to cut at"
    k = refresh[0]
    cut = k + 1 if case == "last" else k + 3
    assert runner_ok(track_args(cap, out, "--template", "--frames", str(cut)))
    state = load_state(out, _body(), 0)
    if case == "inside":   # the case that needs the registration again: templates from a frame inside the kept part
        assert state.template_frame is not None and 0 < state.template_frame < cut - 1, state.template_frame
    else:                  # the last kept frame asked for them itself: the resumed run registers them from it
        assert state.template_frame is None and rows[cut - 1]["terms"].get("template_refresh")
    assert runner_ok(track_args(cap, out, "--template", "--resume"))
    assert lines_of(out) == rows


def runner_ok(args) -> bool:
    res = CliRunner().invoke(main, ["-q", *args])
    assert res.exit_code == 0, res.output
    return True


def test_the_frame_after_a_refit_or_a_jump_is_solved_from_both_starts(tmp_path, monkeypatch):
    """The loop solves a frame whose last frame was flagged refit or pose_jump twice, the second time
    without the prediction; other frames once (unless a diverged predicted solve is retried); and
    only a frame so solved twice is flagged unpredicted."""
    import mvtrack.tracker as trk
    import mvtrack.trackrun as run

    rng = np.random.default_rng(5)

    def noise(i, views):
        return [rng.integers(0, 256, v.shape, dtype=np.uint8) for v in views] if 10 <= i < 12 else views

    cap = synth_capture(tmp_path / "noisy", 24, edit=noise, truth=False)
    solves: list = []   # per frame from the second on: the solves' starts (True: predicted)
    predict, solve = trk.motion_prediction, trk.Tracker.solve_frame
    monkeypatch.setattr(run, "motion_prediction", lambda *a: (solves.append([]), predict(*a))[1])
    monkeypatch.setattr(trk.Tracker, "solve_frame",
                        lambda self, pose, renders, delta: (solves[-1].append(delta is not None),
                                                            solve(self, pose, renders, delta))[1])
    out = tmp_path / "poses.jsonl"
    # (without the template term: with it, this capture's noise makes no pose jump after the loss)
    assert CliRunner().invoke(main, ["-q", *track_args(cap, out, "--no-template")]).exit_code == 0
    rows = lines_of(out)
    assert len(solves) == len(rows) - 1
    after = [k for k in range(2, len(rows)) if trk.SOLVE_BOTH_AFTER & set(rows[k - 1]["flags"])]
    assert after   # the capture has re-fits and jumps
    for k in range(1, len(rows)):
        s = solves[k - 1]
        if k in after:
            assert s == [True, False], (k, s)
        else:
            assert s[0] == (k > 1) and (len(s) == 1 or (len(s) == 2 and not s[1])), (k, s)
        assert "unpredicted" not in rows[k]["flags"] or k in after
