"""``mvtrack plot POSES [--truth TRUTH] --body BODY -o plot.png``."""

from __future__ import annotations

import logging
import re

import click

from . import command

log = logging.getLogger(__name__)


def _size(ctx, param, value):
    if value is None:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", value)
    if not m or int(m.group(1)) < 200 or int(m.group(2)) < 200:
        raise click.BadParameter(f"expected WIDTHxHEIGHT in pixels, at least 200x200, got {value!r}")
    return int(m.group(1)), int(m.group(2))


@command("plot")
@click.argument("poses", metavar="POSES")
@click.option("--truth", type=click.Path(dir_okay=False), help="Ground-truth poses: also plot the error.")
@click.option("--body", "body_path", required=True, type=click.Path(dir_okay=False),
              help="Body model (body.yaml) of the poses.")
@click.option("--fps", type=float, help="Time axis frame / FPS (default: the poses' own time).")
@click.option("--size", default="1600x1200", show_default=True, callback=_size, help="PNG size in pixels.")
@click.option("-o", "--output", required=True, help="PNG file (- for stdout).")
def plot_cmd(poses, truth, body_path, fps, size, output):
    """Plot the joint angles of POSES (.jsonl, - for stdin) over time, one panel per part.

    With --truth, the truth's angles are drawn dashed and a row shows the
    position (mm) and orientation (deg) error over time. Frames whose status is
    not ok are shaded.
    """
    from ..body import load_body
    from ..plot import plot_poses
    from ..posefile import PoseReader

    if fps is not None and not 0 < fps < float("inf"):
        raise click.BadParameter(f"expected a positive finite number, got {fps}", param_hint="--fps")
    body = load_body(body_path)
    reader = PoseReader(poses)
    truth_reader = PoseReader(truth) if truth else None
    summary = plot_poses(body, reader, output, truth=truth_reader, size=size, fps=fps, source=reader.source,
                         truth_source=truth_reader.source if truth_reader else "truth")
    msg = f"plotted {summary['frames']} frames to {output}"
    if "mean_position_mm" in summary:
        msg += (f"; mean error {summary['mean_position_mm']:.1f} mm, "
                f"{summary['mean_rotation_deg']:.2f} deg")
    log.info(msg)
