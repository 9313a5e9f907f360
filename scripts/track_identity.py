"""Do two source trees of mvtrack track the same recordings to the same poses?

Runs the whole ``mvtrack track`` process (as a user does) from each tree on a
few fixed recordings and compares every output line: frame, status, flags,
``terms``, residuals, equations, iterations, and every part's pose (exact, or
within ``--tol`` where only the order of floating-point sums changed). The
per-frame ``timings`` are left out (they are measurements).

Recordings (made once, kept in ``--data``):

* ``pitch``: ``mvtrack simulate --motion pitch --frames 300`` (4 views of 320x240
  in a 640x480 FFV1 quad), tracked with its empty-room clip (``--background``):
  silhouette checks and key-frame re-fits on;
* ``bench``: the bench's walk (:mod:`mvtrack.bench.track`, FFV1 quad), tracked
  as the bench's process table does (background = the temporal median of the
  video), with the defaults and with ``--iterations 1``.

Usage::

    git worktree add --detach /tmp/mvt-base <old commit>
    .venv/bin/python scripts/track_identity.py --base /tmp/mvt-base [--new .]

Exit status 0 when every case matches.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _env(tree: str) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = tree
    return env


def make_data(data: str, tree: str) -> None:
    os.makedirs(data, exist_ok=True)
    py = sys.executable
    if not os.path.exists(os.path.join(data, "pitch", "video.avi")):
        subprocess.run([py, "-m", "mvtrack", "-q", "simulate", "-o", os.path.join(data, "pitch"), "--motion", "pitch",
                        "--frames", "300", "--calibration", "none"], check=True, cwd=tree, env=_env(tree),
                       stdout=subprocess.DEVNULL)
    bench = os.path.join(data, "bench")
    if not os.path.exists(os.path.join(bench, "video_ffv1.avi")):
        os.makedirs(bench, exist_ok=True)
        code = ("import sys; from mvtrack.bench.track import write_process_inputs; "
                "write_process_inputs(sys.argv[1], ('ffv1',))")
        subprocess.run([py, "-c", code, bench], check=True, cwd=tree, env=_env(tree))


def cases(data: str, tree: str) -> dict[str, list[str]]:
    p = os.path.join(data, "pitch")
    b = os.path.join(data, "bench")
    pitch = [os.path.join(p, "rig.yaml"), os.path.join(p, "video.avi"), "--body", os.path.join(p, "body.yaml"),
             "--init", os.path.join(p, "init.jsonl"), "--background", os.path.join(p, "background.avi")]
    bench = [os.path.join(b, "rig.yaml"), os.path.join(b, "video_ffv1.avi"), "--body",
             os.path.join(tree, "configs", "body_default.yaml"), "--init", os.path.join(b, "init.jsonl")]
    return {"pitch": pitch, "bench": bench, "bench-1it": bench + ["--iterations", "1"]}


def run(tree: str, args: list[str], out: str) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "mvtrack", "-q", "track", *args, "-o", out], check=True, cwd=tree,
                   env=_env(tree))
    return time.perf_counter() - t


def _walk(a, b, path, tol, diffs):
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            diffs.append((path, f"keys {sorted(set(a) ^ set(b))}"))
            return 0.0
        return max([_walk(a[k], b[k], f"{path}.{k}", tol, diffs) for k in a], default=0.0)
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            diffs.append((path, f"lengths {len(a)} != {len(b)}"))
            return 0.0
        return max([_walk(x, y, f"{path}[{i}]", tol, diffs) for i, (x, y) in enumerate(zip(a, b))], default=0.0)
    if isinstance(a, float) or isinstance(b, float):
        if not isinstance(a, (int, float)) or not isinstance(b, (int, float)):
            diffs.append((path, f"{a!r} != {b!r}"))
            return 0.0
        d = abs(float(a) - float(b))
        if d > tol:
            diffs.append((path, f"{a!r} != {b!r}"))
        return d
    if a != b:
        diffs.append((path, f"{a!r} != {b!r}"))
    return 0.0


def compare(path_a: str, path_b: str, tol: float, ignore_terms=()) -> tuple[int, float, list]:
    """(frames, largest float difference, differences) of two pose files, timings left out (and the
    ``terms`` keys ``ignore_terms``: what only one side's code writes)."""
    la = [json.loads(s) for s in open(path_a)]
    lb = [json.loads(s) for s in open(path_b)]
    diffs: list = []
    if len(la) != len(lb):
        diffs.append(("lines", f"{len(la)} != {len(lb)}"))
    worst = 0.0
    for a, b in zip(la, lb):
        a.pop("timings", None)
        b.pop("timings", None)
        for key in ignore_terms:
            for line in (a, b):
                if isinstance(line.get("terms"), dict):
                    line["terms"].pop(key, None)
        worst = max(worst, _walk(a, b, f"frame {a.get('frame')}", tol, diffs))
    return len(la), worst, diffs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="source tree of the old code (e.g. a git worktree)")
    ap.add_argument("--new", default=HERE, help="source tree of the new code [this one]")
    ap.add_argument("--data", default="/tmp/mvtrack-identity", help="recordings and outputs")
    ap.add_argument("--tol", type=float, default=1e-9, help="largest allowed float difference")
    ap.add_argument("--only", nargs="*", help="case names (pitch, bench, bench-1it)")
    ap.add_argument("--ignore-terms", nargs="*", default=[],
                    help="terms keys left out of the comparison (one the new code adds, e.g. iou_views)")
    args = ap.parse_args(argv)
    base, new = os.path.abspath(args.base), os.path.abspath(args.new)
    make_data(args.data, new)
    ok = True
    for name, cargs in cases(args.data, new).items():
        if args.only and name not in args.only:
            continue
        out_a = os.path.join(args.data, f"{name}.base.jsonl")
        out_b = os.path.join(args.data, f"{name}.new.jsonl")
        ta = run(base, cargs, out_a)
        tb = run(new, cargs, out_b)
        n, worst, diffs = compare(out_a, out_b, args.tol, args.ignore_terms)
        same = not diffs
        ok &= same
        print(f"{name}: {n} frames, base {ta:.1f} s, new {tb:.1f} s, largest float difference {worst:.2e}: "
              f"{'identical' if same else f'{len(diffs)} DIFFERENCES'}")
        for where, what in diffs[:10]:
            print(f"  {where}: {what}")
        sys.stdout.flush()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
