"""``mvtrack overlay RIG VIDEO... POSES --body BODY -o overlay.mp4 [--every N --png-dir DIR]``."""

from __future__ import annotations

import logging

import click

from . import command, progress_enabled

log = logging.getLogger(__name__)


@command("overlay")
@click.argument("rig_path", metavar="RIG")
@click.argument("videos", metavar="VIDEO...", nargs=-1, required=True)
@click.argument("poses", metavar="POSES")
@click.option("--body", "body_path", required=True, type=click.Path(dir_okay=False),
              help="Body model (body.yaml) of the poses.")
@click.option("-o", "--output", help="Overlay video (.mp4: mp4v, .avi: MJPG, .mkv: lossless FFV1).")
@click.option("--png-dir", type=click.Path(file_okay=False), help="Also write PNG frames to this folder.")
@click.option("--every", type=click.IntRange(min=1), default=1, show_default=True,
              help="Write every N-th frame as PNG (with --png-dir).")
@click.option("--codec", help="Video codec (ffv1, mjpg, mp4v, ... or a FourCC); default by extension.")
@click.option("--alpha", type=click.FloatRange(0.0, 1.0), default=0.45, show_default=True,
              help="Opacity of the part colours.")
@click.option("--max-frames", type=click.IntRange(min=1), help="Draw at most this many frames.")
@click.option("--backend", default="auto", show_default=True,
              type=click.Choice(["auto", "numba", "pyrender", "egl", "osmesa"]), help="Renderer backend.")
def overlay_cmd(rig_path, videos, poses, body_path, output, png_dir, every, codec, alpha, max_frames, backend):
    """Draw the model in the tracked POSES (.jsonl, - for stdin) over the video.

    VIDEO is the quad video, or one video per camera in rig order. Each view
    shows the parts in translucent colours with their outlines; the frame
    number and the pose status are written on every frame.
    """
    from ..body import load_body
    from ..overlay import OverlayStyle, overlay_video
    from ..posefile import PoseReader
    from ..rig import load_rig

    if alpha != alpha:  # NaN passes click's FloatRange
        raise click.BadParameter("expected a number from 0 to 1, got nan", param_hint="--alpha")
    if output is None and png_dir is None:
        raise click.UsageError("give -o VIDEO, --png-dir DIR, or both")
    rig = load_rig(rig_path)
    body = load_body(body_path)
    reader = PoseReader(poses)
    bar = None
    if progress_enabled():
        from tqdm import tqdm

        bar = tqdm(desc="overlay", unit="frame", leave=False)
    try:
        n = overlay_video(rig, body, list(videos), reader, output=output, png_dir=png_dir, every=every,
                          codec=codec, style=OverlayStyle(alpha=alpha), backend=backend,
                          max_frames=max_frames, source=reader.source,
                          progress=bar.update if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    where = " and ".join(x for x in (output, png_dir and f"PNGs in {png_dir}") if x)
    log.info("drew %d frames: %s", n, where)
