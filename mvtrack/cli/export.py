"""``mvtrack export FORMAT POSES --body BODY -o FILE``: BVH, TRC, C3D or CSV."""

from __future__ import annotations

import logging

import click

from . import command

log = logging.getLogger(__name__)

FORMATS = ("bvh", "trc", "c3d", "csv")


def resolve_fps(fps: float | None, rig_path: str | None, frames):
    """--fps, else the rig's fps, else the rate implied by the pose times."""
    from ..export import peek_fps

    if fps is not None:
        if not 0 < fps < float("inf"):
            raise click.BadParameter(f"expected a positive finite number, got {fps}", param_hint="--fps")
        return fps, frames
    if rig_path is not None:
        from ..rig import load_rig

        return load_rig(rig_path, require_calibration=False).fps, frames
    guessed, frames = peek_fps(frames)
    if guessed is None:
        raise click.UsageError("cannot tell the frame rate from the poses: give --fps or --rig")
    log.info("frame rate %.4g from the pose times (give --fps or --rig to set it)", guessed)
    return guessed, frames


@command("export")
@click.argument("fmt", metavar="FORMAT", type=click.Choice(FORMATS))
@click.argument("poses", metavar="POSES")
@click.option("--body", "body_path", required=True, type=click.Path(dir_okay=False),
              help="Body model (body.yaml) the poses were tracked with.")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False),
              help="Rig whose fps sets the frame time (else --fps, else the pose times).")
@click.option("--fps", type=float, help="Frame rate (overrides --rig).")
@click.option("--up", type=click.Choice(["y", "z"]), default=None,
              help="Up axis of the output: y (BVH tools, OpenSim; world (x,y,z) -> (y,z,x)) or z "
                   "(mvtrack's world). Default: y for bvh, z for trc and c3d.")
@click.option("--units", type=click.Choice(["m", "cm", "mm"]), default=None,
              help="Length unit: bvh (default cm) and trc (default mm); c3d is always mm.")
@click.option("--order", type=click.Choice(["zxy", "zyx", "xyz", "xzy", "yxz", "yzx"]), default="zxy",
              show_default=True, help="BVH rotation channel order (intrinsic, R = R1 R2 R3).")
@click.option("-o", "--output", required=True, help="Output file (- for stdout).")
def export_cmd(fmt, poses, body_path, rig_path, fps, up, units, order, output):
    """Export tracked POSES (a pose .jsonl, - for stdin) as BVH, TRC, C3D or CSV.

    \b
    bvh  the body tree with root position and joint rotations per frame
    trc  the body's markers as trajectories (mm); frames not ok are gaps
    c3d  the same markers in C3D (invalid points for frames not ok)
    csv  per frame and part: world position (m) and joint angles (deg, XYZ)
    """
    from ..body import load_body
    from ..export import export
    from ..posefile import PoseReader

    if fmt == "csv" and (up or units):
        raise click.UsageError("csv is written in mvtrack's world axes and metres: --up and --units "
                               "are for bvh, trc and c3d")
    if fmt == "c3d" and units not in (None, "mm"):
        raise click.UsageError("c3d points are written in mm")
    body = load_body(body_path)
    reader = PoseReader(poses)
    fps, frames = resolve_fps(fps, rig_path, iter(reader))
    n = export(fmt, output, body, frames, fps, up=up, units=units, order=order, source=reader.source)
    log.info("wrote %d frames (%s) to %s", n, fmt, "<stdout>" if output == "-" else output)
