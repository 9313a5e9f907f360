"""``mvtrack calibrate RIG VIDEO... --target TARGET.yaml -o RIG_OUT`` and ``mvtrack cameras import/export``.

The ``cameras`` group (import/export of OpenCV/EasyMocap YAML and anipose
TOML camera files) is registered here too, beside the command that produces
calibrated rigs.
"""

from __future__ import annotations

import json
import logging
import os

import click

from . import command, main, progress_enabled

log = logging.getLogger(__name__)


@command("calibrate")
@click.argument("rig_path", metavar="RIG", type=click.Path(dir_okay=False))
@click.argument("videos", metavar="VIDEO...", nargs=-1, required=True)
@click.option("--target", "target_path", required=True, type=click.Path(dir_okay=False),
              help="Calibration target (target.yaml: chessboard, charuco or object).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Calibrated rig (rig.yaml) to write.")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON instead of a table.")
@click.option("--overlays", "overlay_dir", type=click.Path(file_okay=False),
              help="Write a before/after image per camera (CAM.png) into this folder.")
@click.option("--reference", "reference_camera", metavar="CAM",
              help="Boards: the world is the board where camera CAM first sees it.")
@click.option("--reference-frame", type=click.IntRange(min=0), default=None,
              help="Boards: the world is the board in this frame [default: of the frames that the "
                   "most cameras see, the one with the most corners found].")
@click.option("--floor", is_flag=True,
              help="Boards: the reference board lies on the floor, printed side up: world z up, "
                   "floor z = 0, origin at its first inner corner.")
@click.option("--frame", "object_frame", type=click.IntRange(min=0), default=0, show_default=True,
              help="Object targets: the frame to fit.")
@click.option("--distortion", type=click.Choice(["auto", "none", "k1", "k1k2", "k1k2p1p2", "full"]),
              default="auto", show_default=True,
              help="Boards: lens distortion terms to estimate (auto: of none, k1, k1k2 and k1k2p1p2 the "
                   "one the corners support, by the Bayesian information criterion).")
@click.option("--fix-intrinsics", is_flag=True,
              help="Boards: keep the input rig's K and dist, solve the extrinsics only.")
@click.option("--max-views", type=click.IntRange(min=1), default=None,
              help="Boards: most views per camera [default: 40].")
@click.option("--step", type=click.IntRange(min=1), default=1, show_default=True,
              help="Boards: look at every STEP-th frame only.")
@click.option("--frames", "max_frames", type=click.IntRange(min=1), default=None,
              help="Read at most this many frames.")
def calibrate_cmd(rig_path, videos, target_path, output, as_json, overlay_dir, reference_camera,
                  reference_frame, floor, object_frame, distortion, fix_intrinsics, max_views, step,
                  max_frames):
    """Calibrate every camera of RIG from a recording of a known target.

    RIG may hold only camera names, sizes and the tile order. VIDEO is one
    quad video (layout quad) or one video per camera in rig order (layout
    separate); a folder of photos (PNG, JPEG, ...) stands for a video, its
    images in name order. Boards: intrinsics per camera from the views that see the
    board well, extrinsics in the board's frame, one joint bundle adjustment.
    Objects: the paper's model-based fit of the object's edges in one frame.
    The per-camera table (or --json) goes to stdout.
    """
    from .. import boards, calibreport
    from .. import calibrate as cal
    from ..errors import CalibrationError
    from ..rig import load_rig, write_rig
    from ..targets import ObjectTarget, load_target
    from ..video import open_video

    rig = load_rig(rig_path, require_calibration=False)
    target = load_target(target_path)
    paths = list(videos)
    source = ", ".join(paths)
    options = cal.CalibrationOptions(distortion=distortion, reference_frame=reference_frame,
                                     reference_camera=reference_camera, floor=floor,
                                     fix_intrinsics=fix_intrinsics)
    if max_views is not None:
        options.max_views = max_views
    if reference_camera is not None and reference_camera not in rig.names:
        raise click.BadParameter(f"unknown camera {reference_camera} (the rig has {', '.join(rig.names)})",
                                 param_hint="--reference")
    if isinstance(target, ObjectTarget):
        if floor:
            log.info("--floor: an object target already defines the world (its own frame)")
        video = open_video(rig, paths, start=object_frame, max_frames=1)
        try:
            views = next(iter(video), None)
        finally:
            video.close()
        if views is None:
            raise CalibrationError(f"{source}: no frame {object_frame}")
        result = cal.calibrate_object(rig, views, target, options, frame=object_frame)
        images = [{object_frame: v} for v in views]
    else:
        collector = boards.BoardCollector(rig, target)
        video = open_video(rig, paths, max_frames=max_frames)
        bar = None
        if progress_enabled():
            from tqdm import tqdm

            bar = tqdm(total=video.n_frames, unit="frame", desc="detect", leave=False, dynamic_ncols=True)
        try:
            for index, views in video.frames():
                if bar is not None:
                    bar.update(1)
                if index % step:
                    continue
                collector.add(index, views)
        finally:
            video.close()
            if bar is not None:
                bar.close()
        if not collector.detections:
            raise CalibrationError(collector.never_found_message(source))
        log.info("target found in %d views of %d frames", len(collector.detections), collector.n_frames)
        result = cal.calibrate_boards(rig, collector.detections, target, options, source=source)
        images = collector.images
    write_rig(result.rig, output)
    if overlay_dir:
        _write_overlays(calibreport.overlays(result, images), overlay_dir)
    if as_json:
        click.echo(json.dumps({"rig": os.fspath(output), **result.to_dict()}, indent=2))
    else:
        click.echo(calibreport.report_table(result))


def _write_overlays(images: dict, folder: str) -> None:
    import cv2

    from ..errors import OutputError
    from ..fileio import atomic_tmp_path, commit_tmp

    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{folder}: cannot create folder: {exc.strerror}") from None
    for name, img in images.items():
        path = os.path.join(folder, f"{name}.png")
        tmp = atomic_tmp_path(path, suffix=".png")
        if not cv2.imwrite(tmp, img):
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise OutputError(f"{path}: cannot write the image")
        commit_tmp(tmp, path)
    log.info("overlays of %d cameras in %s", len(images), folder)


# ---- mvtrack cameras import/export --------------------------------------------------
def _guarded(name: str):
    """The error handling of :func:`mvtrack.cli.command` for subcommands of a group."""
    from . import guard

    return guard(name)


@main.group("cameras")
def cameras_group():
    """Import or export camera calibrations (OpenCV/EasyMocap YAML, anipose TOML)."""


@cameras_group.command("export")
@click.argument("rig_path", metavar="RIG", type=click.Path(dir_okay=False))
@click.option("--format", "fmt", type=click.Choice(["opencv", "anipose"]), required=True,
              help="opencv: intri.yml + extri.yml (EasyMocap style); anipose: calibration.toml.")
@click.option("-o", "--output", required=True,
              help="opencv: folder for intri.yml and extri.yml; anipose: the .toml file.")
@click.option("--scale", type=float, default=1.0, show_default=True,
              help="anipose: metres per unit of the written translations (0.001 for mm).")
@_guarded("cameras export")
def cameras_export(rig_path, fmt, output, scale):
    """Write the cameras of a calibrated RIG in another tool's format."""
    from .. import camio
    from ..rig import load_rig

    rig = load_rig(rig_path)
    if fmt == "opencv":
        os.makedirs(output, exist_ok=True)
        camio.write_opencv(rig, os.path.join(output, "intri.yml"), os.path.join(output, "extri.yml"))
        log.info("wrote %s and %s", os.path.join(output, "intri.yml"), os.path.join(output, "extri.yml"))
    else:
        if not scale > 0:
            raise click.BadParameter("must be positive", param_hint="--scale")
        camio.write_anipose(rig, output, scale=scale)
        log.info("wrote %s", output)


@cameras_group.command("import")
@click.argument("files", metavar="FILE...", nargs=-1, required=True)
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Rig (rig.yaml) to write.")
@click.option("--rig", "rig_path", type=click.Path(dir_okay=False),
              help="A rig giving the camera order, sizes, layout and fps (cameras must match by name).")
@click.option("--fps", type=float, default=None, help="Frame rate of the new rig [default: the rig's, else 30].")
@click.option("--scale", type=float, default=1.0, show_default=True,
              help="anipose: metres per unit of the file's translations (0.001 for mm).")
@_guarded("cameras import")
def cameras_import(files, output, rig_path, fps, scale):
    """Make a rig from FILE(s): one anipose calibration.toml, or intri.yml and extri.yml."""
    from .. import camio
    from ..rig import load_rig, write_rig

    rig = load_rig(rig_path, require_calibration=False) if rig_path else None
    fmt = camio.guess_format(list(files))
    if fmt == "anipose":
        if not scale > 0:
            raise click.BadParameter("must be positive", param_hint="--scale")
        out = camio.read_anipose(files[0], rig, fps, scale)
    else:
        intri, extri = camio.opencv_pair(list(files))
        out = camio.read_opencv(intri, extri, rig, fps)
    write_rig(out, output)
    log.info("wrote %s (%d cameras)", output, len(out.cameras))
