"""``mvtrack fit-init RIG VIDEO... --body BODY [--guess G] [--at x,y --heading D --preset P] -o INIT.jsonl``."""

from __future__ import annotations

import json
import logging
import os

import click
import numpy as np

from . import command

log = logging.getLogger(__name__)

#: File endings read as still images (a background frame) rather than videos.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: Frames scanned for the temporal-median background when the video's length is unknown.
MEDIAN_SCAN_FRAMES = 300
#: A mean IoU after the fit below this marks the pose ``poor_fit`` (and warns).
MIN_GOOD_IOU = 0.7
#: ... below this (without --fit-body) warns that the body may not match the subject. Measured on
#: simulated kicks fitted with the default body: a subject with its own body file 0.92-0.97; one
#: 1.90 m tall and 15 % thicker 0.80, one 1.60 m and 10 % thinner 0.75 (legs crossed); the same two
#: with --fit-body 0.94 and 0.84.
MIN_BODY_MATCH_IOU = 0.85
#: (Not said where a view is held, fitinit.fill_held_views: the IoU there is against the filled masks.)


def _is_image(path: str) -> bool:
    return os.fspath(path).lower().endswith(IMAGE_SUFFIXES)


def _split_image(rig, img: np.ndarray, path: str) -> list[np.ndarray]:
    """A quad image -> views in rig camera order (the video reader's tile rule)."""
    from ..errors import VideoError

    w, h = rig.tile_size
    H, W = img.shape[:2]
    if (W, H) != (2 * w, 2 * h):
        raise VideoError(f"{path}: image is {W}x{H}, the quad rig needs {2 * w}x{2 * h}")
    out = []
    for name in rig.names:
        k = rig.layout.tiles.index(name)
        r, c = divmod(k, 2)
        out.append(np.ascontiguousarray(img[r * h:(r + 1) * h, c * w:(c + 1) * w]))
    return out


def _read_images(rig, paths: list[str]) -> list[np.ndarray]:
    import cv2

    from ..errors import VideoError

    imgs = []
    for p in paths:
        img = cv2.imread(p, cv2.IMREAD_COLOR)
        if img is None:
            raise VideoError(f"{p}: cannot read the image")
        imgs.append(img)
    if rig.layout.kind == "quad":
        if len(imgs) != 1:
            raise VideoError(f"a quad rig takes one background image, got {len(imgs)}")
        return _split_image(rig, imgs[0], paths[0])
    if len(imgs) != len(rig.cameras):
        raise VideoError(f"a separate-video rig takes one background image per camera, got {len(imgs)}")
    for p, img, cam in zip(paths, imgs, rig.cameras):
        if (img.shape[1], img.shape[0]) != cam.size:
            raise VideoError(f"{p}: image is {img.shape[1]}x{img.shape[0]}, camera {cam.name} is "
                             f"{cam.width}x{cam.height}")
    return imgs


def _read_frame(rig, paths: list[str], frame: int) -> list[np.ndarray]:
    from ..errors import VideoError
    from ..video import open_video

    src = open_video(rig, paths, start=frame, max_frames=1)
    for views in src:
        return views
    raise VideoError(f"{paths[0]}: no frame {frame}")


def _sample_frames(rig, paths: list[str]) -> list[list[np.ndarray]]:
    """Frames sampled evenly across the video(s): list over frames of per-camera views."""
    from ..silhouette import sample_indices
    from ..video import open_video

    src = open_video(rig, paths)
    n = src.n_frames
    if n is None:
        frames = []
        for k, views in enumerate(src):
            frames.append(views)
            if k + 1 >= MEDIAN_SCAN_FRAMES:
                break
        return [frames[i] for i in sample_indices(len(frames))]
    src.close()
    wanted = sample_indices(n)
    out = []
    with open_video(rig, paths) as src:
        for i, views in src.frames():
            if i in wanted:
                out.append(views)
            if i >= wanted[-1]:
                break
    return out


def _backgrounds(rig, videos: list[str], background: tuple[str, ...]):
    """Per camera :class:`~mvtrack.silhouette.Background` (distorted, as recorded)."""
    from ..silhouette import background_from_frames

    if background:
        paths = list(background)
        if all(_is_image(p) for p in paths):
            frames = [_read_images(rig, paths)]
            what = "background image"
        else:
            frames = _sample_frames(rig, paths)
            what = f"{len(frames)} frames of the background clip"
    else:
        frames = _sample_frames(rig, videos)
        what = f"temporal median of {len(frames)} frames sampled across the video"
    log.info("background: %s", what)
    return [background_from_frames([f[i] for f in frames]) for i in range(len(rig.cameras))]


def _print_table(names, before, after, err: bool = False) -> None:
    rows = [("view", "IoU before", "IoU after")]
    rows += [(n, f"{b:.3f}", f"{a:.3f}") for n, b, a in zip(names, before, after)]
    rows.append(("mean", f"{np.mean(before):.3f}", f"{np.mean(after):.3f}"))
    widths = [max(len(r[k]) for r in rows) for k in range(3)]
    for r in rows:
        click.echo("  ".join(c.ljust(w) if k == 0 else c.rjust(w) for k, (c, w) in enumerate(zip(r, widths))),
                   err=err)


@command("fit-init")
@click.argument("rig_path", metavar="RIG", type=click.Path(dir_okay=False))
@click.argument("videos", metavar="VIDEO...", nargs=-1, required=True)
@click.option("--body", "body_path", required=True, type=click.Path(dir_okay=False),
              help="Body model (body.yaml).")
@click.option("--guess", "guess_path", type=click.Path(dir_okay=False),
              help="Starting pose: a pose file (.jsonl: the line of --frame, else the first) or a YAML "
                   "description (at, heading, preset, root_height, joints).")
@click.option("--at", "at", help="Floor position x,y (m) of the body [default: from the silhouettes].")
@click.option("--heading", type=float, help="Heading (deg about +z, 0 = facing +x) [default: searched].")
@click.option("--preset", type=click.Choice(["standing", "arms-out", "t-pose", "walking"]),
              help="Named starting posture [default: standing].")
@click.option("--frame", type=click.IntRange(min=0), default=0, show_default=True, help="Video frame to fit.")
@click.option("--background", multiple=True,
              help="The empty scene: a clip in the rig's layout, or an image (quad image, or one per "
                   "camera; repeat the option) [default: temporal median of the video].")
@click.option("--fit-body", "fit_body_path", type=click.Path(dir_okay=False),
              help="Also fit the body's size, limb lengths and girth; write the fitted body.yaml here.")
@click.option("--overlays", "overlay_dir", type=click.Path(file_okay=False),
              help="Write <camera>_before.png / <camera>_after.png overlays here.")
@click.option("--edges", type=click.FloatRange(min=0.0), default=0.0, show_default=True,
              help="Weight of the image-edge term (0 = silhouettes only).")
@click.option("--colours/--no-colours", default=True, show_default=True,
              help="Also fit groups of similarly coloured parts to the pixels of their colour "
                   "(places limbs seen against the trunk).")
@click.option("--restarts", type=click.IntRange(min=1), default=3, show_default=True,
              help="Fits with different seeds of the limb search; the best silhouette match is kept.")
@click.option("--json", "as_json", is_flag=True, help="Print the IoU report as JSON instead of a table.")
@click.option("-o", "--output", required=True, help="Initial pose (.jsonl, one line), - for stdout.")
def fit_init_cmd(rig_path, videos, body_path, guess_path, at, heading, preset, frame, background,
                 fit_body_path, overlay_dir, edges, colours, restarts, as_json, output):
    """Fit the body model to frame --frame of the VIDEO(s) of a calibrated RIG.

    From a rough guess (a pose file, a YAML description, or --at/--heading/
    --preset; with none of them the position comes from the silhouettes and
    the heading is searched), all motion parameters are refined against the
    foreground silhouettes of every view (background subtraction), coarse to
    fine, with a search over each limb's joints. The per-view silhouette IoU
    before and after is printed on stdout (stderr with -o -); the pose is
    written to -o, its status 'poor_fit' when the mean IoU stays below 0.7.
    Give --background (a clip or image of the empty scene) when the subject
    barely moves: the temporal median of the video then still shows it.
    """
    import cv2

    from ..body import load_body, write_body
    from ..errors import OutputError
    from ..fitinit import HELD_MAX_FOREGROUND, FitOptions, fill_held_views, fit_pose, render_labels
    from ..fitoverlay import overlay_image
    from ..fitsearch import locate_on_floor, search_heading
    from ..guess import (GuessSpec, check_spec_for_body, is_pose_file, load_guess, load_spec, parse_at,
                         pose_from_spec)
    from ..imageops import Undistorter
    from ..motions import root_heading
    from ..posefile import PoseFrame, write_poses
    from ..rig import load_rig
    from ..silhouette import FIT_INIT_OPTIONS, Background, foreground_masks

    if heading is not None and not np.isfinite(heading):
        raise click.BadParameter(f"expected a finite angle in degrees, got {heading}", param_hint="--heading")
    if not np.isfinite(edges):  # click's FloatRange lets nan and inf through
        raise click.BadParameter(f"expected a finite weight, got {edges}", param_hint="--edges")
    rig = load_rig(rig_path)
    body = load_body(body_path)
    at_xy = parse_at(at) if at is not None else None
    # the guess is read and checked before any video is decoded
    overrides = {"at": at_xy, "heading_deg": heading, "preset": preset}
    spec, init, search = None, None, False
    if guess_path is not None and is_pose_file(guess_path):
        init = load_guess(body, guess_path, frame, overrides)
    else:
        spec = load_spec(guess_path) if guess_path is not None else GuessSpec(at=None)
        if guess_path is not None:
            check_spec_for_body(spec, body, os.path.basename(guess_path))
        given = _spec_keys(guess_path) if guess_path is not None else set()
        spec = spec.replace(**{k: v for k, v in overrides.items() if v is not None})
        if at_xy is None and "at" not in given:
            spec = spec.replace(at=None)
        search = heading is None and "heading" not in given
        pose_from_spec(body, spec)
    paths = list(videos)
    views_raw = _read_frame(rig, paths, frame)
    bgs = _backgrounds(rig, paths, background)
    und = [Undistorter(c) for c in rig.cameras]
    views = [u(v) for u, v in zip(und, views_raw)]
    bgs = [Background(u(b.mean), None if b.sigma is None else u(b.sigma)) for u, b in zip(und, bgs)]
    cams = [u.camera for u in und]
    # without the tracker's tolerance of a background one pixel off (silhouette.INTER_FRAME_SHIFT_PX):
    # measured on lossy video it lowered fit-init's error on 5 of 8 recordings (sum 191.6 -> 149.7 mm)
    # but raised the shipped sample's past the 15 mm bound, where the restarts' choice by overlap
    # decides more than the masks do (docs/robustness.md, Session 12)
    masks = foreground_masks(views, bgs, FIT_INIT_OPTIONS)
    if not background and not any(m.any() for m in masks):
        from ..errors import TrackingError

        raise TrackingError(f"frame {frame}: no foreground in any view against the video's temporal median, "
                            "which holds a subject that barely moves: give --background with a clip of the "
                            "empty scene")

    if spec is not None:
        if spec.at is None:
            spec = spec.replace(at=locate_on_floor(cams, masks))
            log.info("placed on the floor at x=%.2f y=%.2f m from the silhouettes", *spec.at)
        if search:
            start, init = search_heading(cams, body, masks,
                                         lambda h: pose_from_spec(body, spec.replace(heading_deg=h)), views=views)
            log.info("heading searched: %.0f deg after a coarse fit from %.0f deg (give --heading to fix it)",
                     np.degrees(root_heading(body, init)), start)
        else:
            init = pose_from_spec(body, spec)

    held = [False] * len(masks)
    init_labels = None
    if not background:   # the temporal median: it holds a subject that stays in place
        init_labels = render_labels(body, cams, init)
        masks, held = fill_held_views(init_labels, masks)
        if any(held):
            log.warning("%s: the video's temporal median holds the subject at frame %d (the foreground near the "
                        "%s covers less than %.0f%% of the model): the fit keeps that pose where the silhouettes "
                        "cannot tell; a clip of the empty scene (--background) can%s",
                        ", ".join(c.name for c, h in zip(cams, held) if h), frame,
                        "guess" if guess_path is not None else "start pose", 100 * HELD_MAX_FOREGROUND,
                        "" if guess_path is not None or (at_xy is not None and heading is not None) else
                        ", and so can a guess (--guess POSE.jsonl, or --at and --heading): the start pose was "
                        "found from these silhouettes")
    opts = FitOptions(fit_body=fit_body_path is not None, edge_weight=edges,
                      colour_weight=FitOptions().colour_weight if colours else 0.0, restarts=restarts)
    res = fit_pose(cams, body, masks, init, opts, views=views)
    res, masks, bounds = _refit_past_shadows(cams, body, res, masks, views, bgs, opts, held, init_labels)
    status = "ok" if float(np.mean(res.iou_after)) >= MIN_GOOD_IOU else "poor_fit"
    if status != "ok":
        log.warning("poor fit: mean silhouette IoU %.2f < %.2f (check the overlays and the guess%s)",
                    float(np.mean(res.iou_after)), MIN_GOOD_IOU,
                    "" if background else "; without --background the silhouettes come from the video's "
                    "temporal median, which holds a subject that barely moves: give a clip of the empty scene")
    elif fit_body_path is None and not any(held) and float(np.mean(res.iou_after)) < MIN_BODY_MATCH_IOU:
        log.warning("mean silhouette IoU %.2f < %.2f: the body may not match the subject's size "
                    "(--fit-body BODY_OUT.yaml fits it; check the overlays)", float(np.mean(res.iou_after)),
                    MIN_BODY_MATCH_IOU)
    report = {"frame": frame, "status": status, "seconds": round(res.seconds, 3),
              "views": {c.name: {"iou_before": round(float(b), 4), "iou_after": round(float(a), 4),
                                 "shadow_bound": round(float(s), 4), "held": h}
                        for c, b, a, s, h in zip(cams, res.iou_before, res.iou_after, bounds, held)},
              "mean_iou_before": round(float(np.mean(res.iou_before)), 4),
              "mean_iou_after": round(float(np.mean(res.iou_after)), 4)}
    if res.body_factors:
        report["body_factors"] = {k: round(v, 4) for k, v in res.body_factors.items()}
    if fit_body_path is not None:
        write_body(res.body, fit_body_path)
        log.info("fitted body written to %s (scale %.3f)", fit_body_path, res.body_factors.get("scale", 1.0))
    extra = {"fit_init": report}
    pf = PoseFrame.from_T(frame, frame / rig.fps, status, res.body, res.T_world_part, extra)
    write_poses([pf], output)
    if overlay_dir is not None:
        try:
            os.makedirs(overlay_dir, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{overlay_dir}: cannot create the overlay folder: {exc.strerror}") from None
        for c, v, m, lb, la in zip(cams, views, masks, res.labels_before, res.labels_after):
            for tag, lab in (("before", lb), ("after", la)):
                p = os.path.join(overlay_dir, f"{c.name}_{tag}.png")
                if not cv2.imwrite(p, overlay_image(v, lab, m)):
                    raise OutputError(f"{p}: cannot write the overlay image")
    err = output == "-"          # the pose itself went to stdout: the report goes to stderr
    if as_json:
        click.echo(json.dumps(report), err=err)
    else:
        _print_table([c.name for c in cams], res.iou_before, res.iou_after, err=err)


def _refit_past_shadows(cams, body, res, masks, views, bgs, opts, held, init_labels):
    """The fit again from its result where a view's cast shadow is darker than the masks' shadow bound
    (:data:`mvtrack.foreground.SHADOW_BOUND_ADAPT`, measured at the fitted pose): those views' masks
    with the measured bound (a view that ``held`` filled with the start pose's ``init_labels`` filled again).
    Returns (the fit, the masks, per view the bound its mask was decided with); the report's 'before'
    stays the guess's."""
    from dataclasses import replace

    from ..fitinit import fit_pose
    from ..foreground import SHADOW_BOUND_ADAPT, shadow_bounds
    from ..silhouette import FIT_INIT_OPTIONS, foreground_mask

    default = FIT_INIT_OPTIONS.shadow_min_brightness
    if not SHADOW_BOUND_ADAPT:
        return res, masks, [default] * len(masks)
    bounds = shadow_bounds(views, bgs, res.labels_after, FIT_INIT_OPTIONS)
    if all(b >= default for b, _ in bounds):
        return res, masks, [default] * len(masks)
    masks = list(masks)
    for vi, (b, n) in enumerate(bounds):
        if b < default:
            log.info("%s: the subject's shadow is darker than the shadow bound (%d pixels away from the fitted "
                     "subject): fitted again with the bound at %.2f of the background's brightness, not %.2f",
                     cams[vi].name, n, b, default)
            masks[vi] = foreground_mask(views[vi], bgs[vi], replace(FIT_INIT_OPTIONS, shadow_min_brightness=b))
            if held[vi]:   # as fill_held_views filled it
                masks[vi] = masks[vi] | (init_labels[vi] > 0)
    again = fit_pose(cams, body, masks, res.pose, opts, views=views)   # (with --fit-body: from the given body)
    return (replace(again, iou_before=res.iou_before, labels_before=res.labels_before,
                    seconds=res.seconds + again.seconds), masks, [b for b, _ in bounds])


def _spec_keys(path: str) -> set:
    """The keys a (validated) YAML description sets."""
    from ..schema import load_yaml

    node = load_yaml(path)
    return set(node.value) if isinstance(node.value, dict) else set()
