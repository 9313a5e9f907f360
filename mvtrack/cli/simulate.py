"""``mvtrack simulate -o OUTDIR --motion M``: a synthetic recording with ground truth."""

from __future__ import annotations

import logging
import os

import click

from . import command, progress_enabled

log = logging.getLogger(__name__)


def _size(value: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"expected WIDTHxHEIGHT, e.g. 320x240, got {value!r}", param_hint="--size")
    if w < 8 or h < 8:
        raise click.BadParameter(f"expected a view of at least 8x8 pixels, got {value!r}", param_hint="--size")
    return w, h


def _dist(value: str | None):
    if value is None:
        return None
    try:
        d = [float(v) for v in value.split(",")]
    except ValueError:
        raise click.BadParameter(f"expected k1[,k2,p1,p2,k3], got {value!r}", param_hint="--dist")
    if not 1 <= len(d) <= 5:
        raise click.BadParameter(f"expected 1 to 5 coefficients, got {len(d)}", param_hint="--dist")
    if not all(abs(v) < float("inf") for v in d):
        raise click.BadParameter(f"expected finite coefficients, got {value!r}", param_hint="--dist")
    return tuple(d + [0.0] * (5 - len(d)))


def _human(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024.0
    return str(n)


@command("simulate")
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder (created; files in it are replaced).")
@click.option("--motion", default="pitch", show_default=True,
              help="pitch | walk | arm_lift | punch | kick | spin | cartwheel | long | a .bvh file; "
                   "join clips with + (e.g. walk+punch+kick).")
@click.option("--bvh-map", type=click.Path(dir_okay=False, exists=True),
              help="YAML mapping BVH joint names to body parts (default: CMU/Mixamo/common names).")
@click.option("--frames", "n_frames", type=click.IntRange(min=1),
              help="Number of frames (default: the whole motion).")
@click.option("--fps", type=click.FloatRange(min=0.1, max=10000.0),
              help="Frame rate (default: the rig's, else the motion's: 30, punch/kick 60, spin 120).")
@click.option("--speed", type=click.FloatRange(min=0.05, max=20.0), default=1.0, show_default=True,
              help="Tempo of built-in motions (0.5: half as fast).")
@click.option("--cameras", "n_cameras", type=click.IntRange(min=1, max=64), default=4, show_default=True,
              help="Cameras in the ring around the subject.")
@click.option("--size", default="320x240", show_default=True, help="Size of one view, WIDTHxHEIGHT.")
@click.option("--radius", type=click.FloatRange(min=0.5, max=100.0), default=4.0, show_default=True,
              help="Ring radius (m).")
@click.option("--height", type=click.FloatRange(min=0.1, max=20.0), default=2.2, show_default=True,
              help="Camera height (m): above head height, as capture rigs mount them, so that a "
                   "board on the floor is seen well enough for calibrate --floor.")
@click.option("--fov", type=click.FloatRange(min=5.0, max=160.0), default=56.0, show_default=True,
              help="Horizontal field of view (deg).")
@click.option("--dist", "dist", help="Lens distortion k1[,k2,p1,p2,k3] of the ring cameras.")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False, exists=True),
              help="Take the cameras (and fps, layout) from this rig.yaml instead of a ring.")
@click.option("--layout", type=click.Choice(["quad", "separate"]),
              help="quad: one 2x2 video (4 cameras); separate: one video per camera. Default: quad for 4.")
@click.option("--body", "body_path", type=click.Path(dir_okay=False, exists=True),
              help="Body model (default: the shipped 12-part body).")
@click.option("--codec", default="ffv1", show_default=True,
              help="ffv1 (lossless), mjpg or mp4v (lossy), or a FourCC.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of everything random.")
@click.option("--noise", type=click.FloatRange(min=0.0, max=100.0), default=2.0, show_default=True,
              help="Sensor noise, standard deviation in grey levels.")
@click.option("--blur", type=click.IntRange(min=1, max=64), default=1, show_default=True,
              help="Motion blur: sub-frames averaged over the shutter time (1: none).")
@click.option("--shading", type=click.Choice(["lambert", "flat"]), default="lambert", show_default=True)
@click.option("--background", type=click.Choice(["room", "plain"]), default="room", show_default=True,
              help="A textured room, or plain green.")
@click.option("--textures", "texture_mode", type=click.Choice(["outfit", "parts"]), default="outfit",
              show_default=True, help="Shirt and trousers, or a different pattern on every part.")
@click.option("--texture-image", type=click.Path(dir_okay=False, exists=True),
              help="An image file wrapped round the clothed parts instead of patterns.")
@click.option("--shadow", type=click.FloatRange(min=0.0, max=1.0, max_open=True), default=0.0, show_default=True,
              help="The subject's cast shadow on the floor: the fraction of the floor's light its core "
                   "removes (0: none; 0.43: the room's light blocked entirely).")
@click.option("--calibration", type=click.Choice(["chessboard", "charuco", "none"]), default="chessboard",
              show_default=True, help="Also record a calibration board moved through the volume.")
@click.option("--calib-frames", type=click.IntRange(min=1), default=40, show_default=True)
@click.option("--background-frames", type=click.IntRange(min=0), default=10, show_default=True,
              help="Frames of the empty room (background.avi) for background subtraction; 0: none.")
@click.option("--save-labels", is_flag=True, help="Also write the true region images (labels/CAM/FRAME.png).")
@click.option("--backend", default="auto", show_default=True,
              help="Region renderer backend: auto | numba | pyrender | egl | osmesa.")
@click.option("--renderer", type=click.Choice(["numpy", "pyrender"]), default="numpy", show_default=True,
              help="Colour views: numpy (textures evaluated per pixel) or pyrender (textured meshes and room "
                   "through GL; --backend egl|osmesa picks its GL platform).")
def simulate_cmd(out_dir, motion, bvh_map, n_frames, fps, speed, n_cameras, size, radius, height, fov, dist,
                 rig_path, layout, body_path, codec, seed, noise, blur, shading, background, texture_mode,
                 texture_image, shadow, calibration, calib_frames, background_frames, save_labels, backend, renderer):
    """Write a synthetic multi-view recording of a textured subject with its ground truth.

    \b
    OUTDIR gets rig.yaml (true cameras), rig_uncalibrated.yaml, body.yaml and
    meshes/, video.avi (quad; separate: video_CAM.avi), truth.jsonl (every
    frame), init.jsonl (frame 0), guess.yaml (a rough guess for fit-init),
    calib.avi and target.yaml (unless --calibration none), background.avi (the
    empty room), simulation.yaml. The world: the calibration board's place on
    the floor (calibrate --floor --reference-frame 0 recovers it).
    The same --seed gives the same files. A summary is printed on stdout.
    """
    from ..simulate import Appearance, SimOptions, simulate

    for hint, v in (("--fps", fps), ("--speed", speed), ("--radius", radius), ("--height", height),
                    ("--fov", fov), ("--noise", noise), ("--blur", blur), ("--shadow", shadow)):
        if isinstance(v, float) and v != v:  # NaN passes click's FloatRange
            raise click.BadParameter("expected a number, got nan", param_hint=hint)
    opts = SimOptions(motion=motion, n_frames=n_frames, fps=fps, speed=speed, bvh_map=bvh_map, body=body_path,
                      rig=rig_path, n_cameras=n_cameras, size=_size(size), radius=radius, height=height, fov=fov,
                      dist=_dist(dist), layout=layout, codec=codec, seed=seed, noise=noise, blur=blur,
                      appearance=Appearance(shading, background, texture_mode, texture_image, shadow),
                      calibration=calibration, calib_frames=calib_frames, save_labels=save_labels,
                      background_frames=background_frames, backend=backend, renderer=renderer)
    bar = None
    if progress_enabled():
        from tqdm import tqdm

        bar = tqdm(unit="frame", desc="simulate", leave=False)

    def progress(k, total):
        if bar is not None:
            bar.total = total
            bar.update(k - bar.n)

    try:
        res = simulate(out_dir, opts, progress)
    finally:
        if bar is not None:
            bar.close()
    cams = res.rig.cameras
    w, h = cams[0].size
    click.echo(f"{res.out_dir}: {res.motion}, {res.n_frames} frames at {res.fps:g} fps "
               f"({res.n_frames / res.fps:.2f} s), {len(cams)} cameras of {w}x{h} ({res.rig.layout.kind}), "
               f"seed {seed}, fastest marker {res.peak_speed:.1f} m/s")
    for p in res.files:
        size_b = os.path.getsize(p) if os.path.isfile(p) else 0
        click.echo(f"  {os.path.relpath(p, res.out_dir):<24} {_human(size_b):>10}")
    if save_labels:
        click.echo(f"  {'labels/':<24} {res.n_frames} x {len(cams)} PNG")
