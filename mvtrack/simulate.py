"""Synthetic multi-view recordings with ground truth (``mvtrack simulate``).

:func:`simulate` writes into an output folder what a real quad-unit recording
would give mvtrack, plus the truth:

================================  =============================================
``rig.yaml``                      the true cameras (intrinsics, distortion, poses)
``rig_uncalibrated.yaml``         the same rig before calibration (sizes only)
``body.yaml`` + ``meshes/``       the body model (``arm_lift``: 2 free dofs)
``video.avi``                     the quad video (``separate``: ``video_<cam>.avi``)
``truth.jsonl``                   the true pose of every frame
``init.jsonl``                    the true first-frame pose
``guess.yaml``                    a rough first-frame guess (position, heading)
``calib.avi`` + ``target.yaml``   a board moved through the volume (optional)
``background.avi``                the empty room (``background_<cam>.avi``; optional)
``labels/<cam>/<frame>.png``      region images of the truth (optional)
``simulation.yaml``               the settings, to reproduce the folder
================================  =============================================

The world (ring cameras): as a lab defines it, by the calibration board
lying on the floor (its first inner corner the origin, z up); the volume
centre, about which cameras and subject are placed, lies 0.3-0.8 m from it so
that a camera sees the board. The calibration recording's first frame shows
the board there, so ``mvtrack calibrate --floor --reference-frame 0`` gives
back this world. Cameras from ``--rig`` keep their own world.

How a view is made: the region renderer gives part labels and depth at every
pixel of a pinhole view; each foreground pixel is back-projected with its
depth to the camera frame, taken to the world and into its part's frame,
where that part's solid texture and the shading are evaluated; background
pixels see the room along their ray. ``renderer="pyrender"`` draws the same
scene with GL instead (:mod:`mvtrack.render_color`: the solid textures baked
into per-part texture atlases, the room as a textured box, pyrender's
directional light for the lambert shading), numpy stays the default. A distorted camera renders a larger
pinhole view which is then distorted with ``cv2.remap`` (each distorted pixel
looks up its undistorted location), so the video is what a real lens gives.
Motion blur averages sub-frame renders over the shutter time; sensor noise is
Gaussian. ``Appearance.shadow`` casts the subject's shadow on the floor along the room's
light (:mod:`mvtrack.shadows`; the numpy renderer only); the background clip stays empty.
Everything random is drawn from generators spawned from one seed (motion, appearance, noise,
calibration): the same seed gives the same files.
"""

from __future__ import annotations

import logging
import os
from dataclasses import asdict, dataclass, field
from typing import Callable, Sequence

import numpy as np
import yaml

from . import motions as M
from .body import Body, load_body, load_default_body, write_body
from .camera import Camera, backproject, look_at
from .errors import InputError, OutputError
from .fileio import atomic_write_text
from .kinematics import Pose, forward_kinematics
from .posefile import PoseFrame, write_poses
from .rig import Layout, Rig, load_rig, write_rig
from . import textures as tex

log = logging.getLogger(__name__)

#: Where ring cameras look (world, m): the middle of a standing body.
LOOK_AT = (0.0, 0.0, 1.0)
#: Defaults of the camera ring and views; cameras above head height looking
#: down a little (a board on the floor is then detectable in 320x240 views).
DEFAULT_SIZE = (320, 240)
DEFAULT_FOV_DEG = 56.0
DEFAULT_RADIUS = 4.0
DEFAULT_HEIGHT = 2.2
#: Sensor noise (grey levels, standard deviation) by default.
DEFAULT_NOISE = 2.0
#: Fraction of the frame interval the shutter is open (motion blur).
SHUTTER = 0.5
#: Background colour of ``background="plain"`` (BGR 0..1): pure green, which
#: no texture produces exactly, so the foreground can be told from it.
PLAIN_BACKGROUND = (0.0, 1.0, 0.0)
#: Calibration boards: a chessboard (inner corners, square m) and a ChArUco
#: board (squares, square, marker m, dictionary), sized for 320x240 views at 4 m
#: (measured, a 40-frame recording of the default ring, calibrate --floor: with 150 mm
#: squares the board on the floor in frame 0 was found by no camera, and cam1 in 6
#: frames, none shared; with 250 mm squares every camera in 18-20 frames, camera centres
#: within 4 mm and rotations within 0.11 degrees of the truth).
CHESSBOARD = ((9, 6), 0.12)
CHARUCO = ((7, 5), 0.25, 0.19, "DICT_4X4_50")
CALIBRATIONS = ("chessboard", "charuco", "none")
DEFAULT_CALIB_FRAMES = 40
#: Frames of the empty room (a background clip for background subtraction).
DEFAULT_BACKGROUND_FRAMES = 10
#: Newton iterations and step tolerance (normalised units) of undistortion.
UNDISTORT_ITERS = 30
UNDISTORT_TOL = 1e-12
#: Margin (pixels) kept around the undistorted extent of a distorted view.
DISTORT_PAD = 2
#: Where the calibration board lies on the floor in the calibration
#: recording's first frame: its centre this far (m) from the volume centre
#: towards cam2 (its long side across cam2's view, inside its field of view).
FLOOR_BOARD_OFFSET = 0.5
#: Colour renderers: the per-pixel numpy path, or pyrender (mvtrack.render_color).
RENDERERS = ("numpy", "pyrender")
#: Rounding of the rough guess written to guess.yaml: position (m), heading (deg).
GUESS_STEP_M = 0.1
GUESS_STEP_DEG = 15.0


# ---------------------------------------------------------------------------
# cameras


def ring_rig(n: int = 4, radius: float = DEFAULT_RADIUS, height: float = DEFAULT_HEIGHT,
             size: tuple[int, int] = DEFAULT_SIZE, fov_deg: float = DEFAULT_FOV_DEG, fps: float = 30.0,
             layout: str | None = None, dist: Sequence[float] | None = None, target=LOOK_AT,
             centre=(0.0, 0.0)) -> Rig:
    """A ring of ``n`` cameras around the volume, ``cam1`` on +x, anticlockwise.

    Each looks at ``target`` (relative to the floor point ``centre``) from
    ``radius`` metres (horizontal distance) at ``height``; ``fov_deg`` is the
    horizontal field of view. ``layout`` ``quad`` (needs n = 4; the default
    then) or ``separate``.
    """
    if n < 1:
        raise InputError(f"cameras: expected at least 1, got {n}")
    if not radius > 0 or not 1.0 < fov_deg < 170.0:
        raise InputError(f"ring: radius must be positive and fov within (1, 170) degrees, got "
                         f"radius={radius}, fov={fov_deg}")
    layout = layout or ("quad" if n == 4 else "separate")
    if layout == "quad" and n != 4:
        raise InputError(f"layout quad needs 4 cameras, got {n} (use --layout separate)")
    w, h = size
    f = (w / 2.0) / np.tan(np.radians(fov_deg) / 2.0)
    K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    cams = []
    c = np.array([centre[0], centre[1], 0.0])
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = c + np.array([radius * np.cos(a), radius * np.sin(a), height])
        cams.append(Camera(f"cam{i + 1}", (w, h), K, np.zeros(5) if dist is None else np.asarray(dist, float),
                           look_at(eye, c + np.asarray(target, float)), eye))
    tiles = tuple(c.name for c in cams) if layout == "quad" else ()
    return Rig(float(fps), Layout(layout, tiles), tuple(cams))


def uncalibrated(rig: Rig) -> Rig:
    """The rig as a user has it before calibration: names, sizes, layout."""
    return rig.with_cameras([Camera(c.name, c.size, calibrated=False) for c in rig.cameras])


def undistort_pixels(cam: Camera, uv: np.ndarray) -> np.ndarray:
    """(N, 2) distorted pixels -> (N, 2) ideal normalised coordinates (Newton on the lens model)."""
    from .camera import project_cam, projection_jacobian

    uv = np.asarray(uv, float)
    K = np.asarray(cam.K)
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    x = (uv[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    xy = np.stack([x, y], axis=1)
    for _ in range(UNDISTORT_ITERS):
        p = np.c_[xy, np.ones(len(xy))]
        r = project_cam(K, cam.dist, p) - uv
        J = projection_jacobian(K, cam.dist, p)[:, :, :2]
        step = np.linalg.solve(J, r[:, :, None])[:, :, 0]
        xy = xy - step
        if np.abs(step).max() < UNDISTORT_TOL:
            break
    return xy


def _padded_pinhole(cam: Camera) -> tuple[Camera, np.ndarray, np.ndarray]:
    """A pinhole camera covering a distorted camera's view, and the remap tables.

    Returns the pinhole camera (same focal lengths, larger image) and
    ``map_x, map_y`` (H, W) float32: for each distorted pixel its location in
    the pinhole image.
    """
    w, h = cam.size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    xy = undistort_pixels(cam, np.stack([u.ravel(), v.ravel()], axis=1))
    K = np.asarray(cam.K)
    pu = K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2]
    pv = K[1, 1] * xy[:, 1] + K[1, 2]
    x0 = int(np.floor(min(pu.min(), 0))) - DISTORT_PAD
    y0 = int(np.floor(min(pv.min(), 0))) - DISTORT_PAD
    x1 = int(np.ceil(max(pu.max(), w - 1))) + DISTORT_PAD
    y1 = int(np.ceil(max(pv.max(), h - 1))) + DISTORT_PAD
    Kp = K.copy()
    Kp[0, 2] -= x0
    Kp[1, 2] -= y0
    pin = cam.replace(K=Kp, dist=np.zeros(5), size=(x1 - x0 + 1, y1 - y0 + 1))
    return pin, (pu - x0).reshape(h, w).astype(np.float32), (pv - y0).reshape(h, w).astype(np.float32)


# ---------------------------------------------------------------------------
# the scene


@dataclass
class Appearance:
    """How the subject and the background look."""

    shading: str = "lambert"
    background: str = "room"     # room | plain
    texture_mode: str = "outfit"  # outfit | parts
    texture_image: str | None = None
    shadow: float = 0.0           # cast shadow on the floor: the light its core removes (0: none)


class Scene:
    """Colour views of a posed body in a room, for a rig's cameras.

    Args:
        body: the body model.
        cameras: the rig's cameras (distortion honoured).
        appearance: textures, shading, background.
        rng: draws the textures and the room.
        backend: the region renderer's backend (with ``renderer="pyrender"``:
            ``egl``/``osmesa`` pick the GL platform; labels then come from the
            colour renderer's scene unless the backend is numba).
        renderer: colour views from ``"numpy"`` (per pixel) or ``"pyrender"``
            (:class:`mvtrack.render_color.ColorRenderer`); the same seed gives
            the same textures and room either way.
    """

    def __init__(self, body: Body, cameras: Sequence[Camera], appearance: Appearance,
                 rng: np.random.Generator, backend: str = "auto", renderer: str = "numpy"):
        from .render import Renderer, resolve_backend

        if renderer not in RENDERERS:
            raise InputError(f"renderer: expected one of {', '.join(RENDERERS)}, got {renderer!r}")

        if appearance.shading not in tex.SHADING:
            raise InputError(f"shading: expected one of {', '.join(tex.SHADING)}, got {appearance.shading!r}")
        if appearance.background not in ("room", "plain"):
            raise InputError(f"background: expected room or plain, got {appearance.background!r}")
        if not 0.0 <= appearance.shadow < 1.0:
            raise InputError(f"shadow: expected a strength in [0, 1), got {appearance.shadow!r}")
        if appearance.shadow > 0 and renderer != "numpy":
            raise InputError("shadow: cast shadows are drawn by the numpy renderer only (--renderer numpy)")
        self.body = body
        self.cameras = tuple(cameras)
        self.appearance = appearance
        self.textures = tex.outfit(body, rng, appearance.texture_mode, appearance.texture_image)
        self.normals = [tex.PartNormals(p.vertices, p.faces) for p in body.parts]
        half = max(tex.ROOM_HALF, max(float(np.abs(c.t_world_cam[:2]).max()) for c in self.cameras) + 1.0)
        height = max(tex.ROOM_HEIGHT, max(float(c.t_world_cam[2]) for c in self.cameras) + 0.5)
        self.room = tex.Room.random(rng, half=half, height=height, shading=appearance.shading)
        self.pinholes, self.maps = [], []
        for c in self.cameras:
            if c.has_distortion:
                pin, mx, my = _padded_pinhole(c)
                self.pinholes.append(pin)
                self.maps.append((mx, my))
            else:
                self.pinholes.append(c)
                self.maps.append(None)
        self.renderer_kind = renderer
        self.color = None
        if renderer == "pyrender":
            chosen = resolve_backend(backend)
            # a second pyrender scene in this process would make the context re-upload
            # both scenes at every switch: labels then come from the colour scene
            self.renderer = Renderer(body, self.pinholes, backend="numba") if chosen == "numba" else None
            self.color = self._color_renderer(chosen)
            self.backgrounds = [np.asarray(b, np.float64) for b in self.color.backgrounds]
            return
        self.renderer = Renderer(body, self.pinholes, backend=backend)
        self.shadow = None
        self._shadow_of = (None, None)  # (pose bytes, coverage): the views of one pose share it
        if appearance.shadow > 0:
            from .shadows import FloorShadow

            self.shadow = FloorShadow([p.vertices for p in body.parts], [p.faces for p in body.parts],
                                      self.pinholes, self.room.half)
        if appearance.background == "plain":
            self.backgrounds = [np.broadcast_to(np.array(PLAIN_BACKGROUND), (c.height, c.width, 3)).copy()
                                for c in self.pinholes]
        else:
            self.backgrounds = [tex.background_image(self.room, c) for c in self.pinholes]

    def _color_renderer(self, backend: str):
        from . import render_color as RC

        footprint = RC.nominal_footprint(self.pinholes)
        plain = self.appearance.background == "plain"
        quads = [] if plain else RC.room_quads(self.room, footprint * RC.ROOM_TEXELS_PER_FOOTPRINT)
        return RC.ColorRenderer.from_body(
            self.body, self.textures, self.pinholes, background=quads,
            bg_color=PLAIN_BACKGROUND if plain else (0.0, 0.0, 0.0), shading=self.appearance.shading,
            footprint=footprint, platform=backend if backend in ("egl", "osmesa") else None)

    def _labels(self, i: int, T_world_part: np.ndarray) -> np.ndarray:
        if self.renderer is not None:
            return self.renderer.render(T_world_part, i)[0]
        return self.color.render_labels(T_world_part, i)

    def shade(self, i: int, T_world_part: np.ndarray, labels: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Pinhole view ``i``: (H, W, 3) float BGR in [0, 1] and (H, W) uint8 labels
        (None with ``labels=False`` on the pyrender path, which renders them separately)."""
        if self.color is not None:
            img = self.color.render(T_world_part, i)
            return img, (self._labels(i, T_world_part) if labels else None)
        labels, depth = self.renderer.render(T_world_part, i)
        cam = self.pinholes[i]
        img = self.backgrounds[i].copy()
        if self.shadow is not None:
            key = np.asarray(T_world_part, float).tobytes()
            if self._shadow_of[0] != key:
                self._shadow_of = (key, self.shadow.coverage(T_world_part))
            img *= self.shadow.factors(i, self._shadow_of[1], self.appearance.shadow)[..., None]
        v, u = np.nonzero(labels)
        if len(u):
            p_cam = backproject(cam.K, np.stack([u, v], axis=1), depth[v, u])
            p_world = cam.cam_to_world(p_cam)
            lab = labels[v, u].astype(np.int64) - 1
            for j in np.unique(lab):
                m = lab == j
                R, t = T_world_part[j, :3, :3], T_world_part[j, :3, 3]
                p_part = (p_world[m] - t) @ R
                col = tex._call(self.textures[j], p_part, depth[v[m], u[m]] / cam.fx)
                if self.appearance.shading == "lambert":
                    col = col * tex.lambert(self.normals[j](p_part) @ R.T)[:, None]
                img[v[m], u[m]] = col
        return img, labels

    def empty_view(self, i: int) -> np.ndarray:
        """View ``i`` of the room without the subject: (H, W, 3) float BGR in [0, 1]."""
        import cv2

        img = self.backgrounds[i]
        if self.maps[i] is not None:
            mx, my = self.maps[i]
            img = cv2.remap(img.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return img

    def view(self, i: int, T_list: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """View ``i`` averaged over the sub-frame poses ``T_list`` (motion blur), as the
        real (distorted) camera sees it: (H, W, 3) float BGR in [0, 1], labels of the
        middle pose."""
        import cv2

        acc = None
        mid = len(T_list) // 2
        labels = None
        for k, T in enumerate(T_list):
            img, lab = self.shade(i, T, labels=k == mid)
            acc = img if acc is None else acc + img
            if k == mid:
                labels = lab
        acc = acc / len(T_list)
        if self.maps[i] is not None:
            mx, my = self.maps[i]
            acc = cv2.remap(acc.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            labels = cv2.remap(labels, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return acc, labels


def to_uint8(img: np.ndarray, noise: float, rng: np.random.Generator | None) -> np.ndarray:
    """Float BGR [0, 1] -> uint8 with Gaussian sensor noise of ``noise`` grey levels."""
    x = img.astype(np.float64) * 255.0
    if noise > 0 and rng is not None:
        x = x + rng.normal(0.0, noise, x.shape)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def subframe_poses(body: Body, poses: list[Pose], f: int, n_sub: int, shutter: float = SHUTTER) -> list[np.ndarray]:
    """(P, 4, 4) poses of ``n_sub`` instants spread over the shutter time around frame ``f``."""
    if n_sub <= 1:
        return [forward_kinematics(body, poses[f])]
    out = []
    for s in np.linspace(-shutter / 2, shutter / 2, n_sub):
        if s < 0 and f > 0:
            p = M.blend_poses(poses[f - 1], poses[f], 1.0 + s)
        elif s > 0 and f + 1 < len(poses):
            p = M.blend_poses(poses[f], poses[f + 1], s)
        else:
            p = poses[f]
        out.append(forward_kinematics(body, p))
    return out


# ---------------------------------------------------------------------------
# motions


def motion_duration(spec: str) -> float | None:
    """Natural length (s) of a motion spec, None where it has none (``long``)."""
    parts = spec.split("+")
    total = 0.0
    for s in parts:
        if s.lower().endswith(".bvh"):
            from .bvh import load_bvh

            b = load_bvh(s)
            total += (b.n_frames - 1) * b.frame_time
        elif s == "long":
            return None
        else:
            total += M.builtin(s).duration
    return total + M.TRANSITION_S * (len(parts) - 1)


def make_motion(spec: str, body: Body, n_frames: int, fps: float, rng: np.random.Generator,
                speed: float = 1.0, bvh_map: str | None = None, target=None) -> list[Pose]:
    """Poses of a motion spec: a built-in name, a ``.bvh`` path, ``long``, or
    several joined by ``+`` (each clip re-anchored, smooth transitions).

    ``target``: where the arm lift points (camera 1).
    """
    from .bvh import bvh_motion

    clips = []
    specs = spec.split("+")
    for s in specs:
        if s.lower().endswith(".bvh"):
            fn = bvh_motion(s, bvh_map)
            n = int(round(fn.duration * fps)) + 1 if len(specs) > 1 else n_frames
            clips.append(fn(body, n, fps, rng))
        else:
            m = M.builtin(s)
            kw = {"speed": speed}
            if s == "arm_lift" and target is not None:
                kw["target"] = target
            n = int(round(m.duration * fps / speed)) if len(specs) > 1 else n_frames
            clips.append(m.fn(body, max(n, 1), fps, rng, **kw))
    poses = M.concat(body, clips, fps) if len(clips) > 1 else clips[0]
    if len(poses) < n_frames:
        poses = poses + [poses[-1].copy() for _ in range(n_frames - len(poses))]
    return poses[:n_frames]


# ---------------------------------------------------------------------------
# the recording


@dataclass
class SimOptions:
    """Everything :func:`simulate` needs (the CLI's options)."""

    motion: str = "pitch"
    n_frames: int | None = None       # default: the motion's own length
    fps: float | None = None          # default: the rig's, else the motion's intended rate
    speed: float = 1.0
    bvh_map: str | None = None
    body: str | None = None           # body.yaml (default: the shipped 12-part body)
    rig: str | None = None            # cameras from a rig.yaml instead of a ring
    n_cameras: int = 4
    size: tuple[int, int] = DEFAULT_SIZE
    radius: float = DEFAULT_RADIUS
    height: float = DEFAULT_HEIGHT
    fov: float = DEFAULT_FOV_DEG
    dist: tuple[float, ...] | None = None
    layout: str | None = None
    codec: str = "ffv1"
    seed: int = 0
    noise: float = DEFAULT_NOISE
    blur: int = 1
    appearance: Appearance = field(default_factory=Appearance)
    calibration: str = "chessboard"
    calib_frames: int = DEFAULT_CALIB_FRAMES
    floor_board: bool = True          # the world origin where the board lies on the floor (ring rigs)
    save_labels: bool = False
    background_frames: int = DEFAULT_BACKGROUND_FRAMES
    backend: str = "auto"
    renderer: str = "numpy"           # colour views: numpy | pyrender (mvtrack.render_color)


@dataclass
class SimResult:
    out_dir: str
    files: list[str]
    n_frames: int
    fps: float
    rig: Rig
    motion: str
    peak_speed: float  # m/s, fastest marker
    calib_frames: int = 0


def _video_paths(out_dir: str, rig: Rig, stem: str) -> list[str]:
    if rig.layout.kind == "quad":
        return [os.path.join(out_dir, f"{stem}.avi")]
    return [os.path.join(out_dir, f"{stem}_{c.name}.avi") for c in rig.cameras]


def _guess(body: Body, pose: Pose) -> dict:
    """A rough first-frame guess as a user would write it (fit-init's description)."""
    h = np.degrees(M.root_heading(body, pose))
    at = np.round(np.asarray(pose.t_root[:2]) / GUESS_STEP_M) * GUESS_STEP_M
    return {"at": [round(float(v), 3) for v in at], "heading": float(round(h / GUESS_STEP_DEG) * GUESS_STEP_DEG),
            "preset": "standing"}


def _peak_speed(body: Body, poses: list[Pose], fps: float) -> float:
    from .kinematics import markers_world

    if len(poses) < 2 or not body.marker_list:
        return 0.0
    R, t = M.poses_to_arrays(poses)
    T = M.fk_batch(body, R, t)
    mk = np.stack([markers_world(body, T[f])[1] for f in range(len(T))])
    return float(np.linalg.norm(np.diff(mk, axis=0), axis=2).max() * fps)


def simulate(out_dir: str | os.PathLike, opts: SimOptions,
             progress: Callable[[int, int], None] | None = None) -> SimResult:
    """Write a synthetic recording into ``out_dir`` (see the module docstring).

    ``progress(done, total)`` is called after each frame written (video
    frames, then calibration frames).
    """
    from .video import VideoSink

    out_dir = os.fspath(out_dir)
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out_dir}: cannot create the output folder: {exc.strerror}") from None
    if opts.blur < 1:
        raise InputError(f"blur: expected at least 1 sub-frame, got {opts.blur}")
    if opts.noise < 0:
        raise InputError(f"noise: expected a non-negative standard deviation, got {opts.noise}")
    if opts.renderer not in RENDERERS:
        raise InputError(f"renderer: expected one of {', '.join(RENDERERS)}, got {opts.renderer!r}")
    if opts.calibration not in CALIBRATIONS:
        raise InputError(f"calibration: expected one of {', '.join(CALIBRATIONS)}, got {opts.calibration!r}")
    ss = np.random.SeedSequence(int(opts.seed))
    rng_motion, rng_look, rng_noise, rng_calib = (np.random.default_rng(s) for s in ss.spawn(4))
    body = load_body(opts.body) if opts.body else load_default_body()
    specs = opts.motion.split("+")
    centre = np.zeros(2)  # the volume centre on the floor (world)
    if opts.rig:
        rig = load_rig(opts.rig)
        if opts.fps is not None:
            rig = Rig(float(opts.fps), rig.layout, rig.cameras)
        if opts.layout is not None and opts.layout != rig.layout.kind:
            tiles = tuple(c.name for c in rig.cameras) if opts.layout == "quad" else ()
            if opts.layout == "quad" and len(rig.cameras) != 4:
                raise InputError(f"{opts.rig}: layout quad needs 4 cameras, the rig has {len(rig.cameras)}")
            rig = Rig(rig.fps, Layout(opts.layout, tiles), rig.cameras)
    else:
        fps = opts.fps
        if fps is None:
            first = specs[0]
            fps = 30.0 if first.lower().endswith(".bvh") else M.builtin(first).fps
        if opts.floor_board:  # the world is where the board lies (with or without its recording)
            kind = opts.calibration if opts.calibration != "none" else "chessboard"
            centre = -_floor_board_origin(make_target(kind), opts.n_cameras)
        rig = ring_rig(opts.n_cameras, opts.radius, opts.height, tuple(opts.size), opts.fov, fps,
                       opts.layout, opts.dist, centre=centre)
    fps = rig.fps
    n_frames = opts.n_frames
    if n_frames is None:
        dur = motion_duration(opts.motion)
        if dur is None:
            raise InputError(f"motion {opts.motion}: give the number of frames (--frames)")
        n_frames = int(round(dur * fps / (opts.speed if not opts.motion.endswith(".bvh") else 1.0))) + 1
    if n_frames < 1:
        raise InputError(f"frames: expected at least 1, got {n_frames}")
    poses = make_motion(opts.motion, body, n_frames, fps, rng_motion, opts.speed, opts.bvh_map,
                        target=rig.cameras[0].t_world_cam - np.r_[centre, 0.0])
    if np.any(centre != 0):
        poses = M.yaw_poses(body, poses, 0.0, (0.0, 0.0), centre)
    out_body = M.arm_lift_body(body) if opts.motion == "arm_lift" else body

    files = []

    def out(name):
        p = os.path.join(out_dir, name)
        files.append(p)
        return p

    write_rig(rig, out("rig.yaml"))
    write_rig(uncalibrated(rig), out("rig_uncalibrated.yaml"))
    write_body(out_body, out("body.yaml"))
    T_all = [forward_kinematics(body, p) for p in poses]
    frames = [PoseFrame.from_T(f, f / fps, "ok", body, T) for f, T in enumerate(T_all)]
    write_poses(frames, out("truth.jsonl"))
    write_poses(frames[:1], out("init.jsonl"))
    atomic_write_text(out("guess.yaml"), yaml.safe_dump(_guess(body, poses[0]), sort_keys=False))

    scene = Scene(body, rig.cameras, opts.appearance, rng_look, backend=opts.backend, renderer=opts.renderer)
    total = n_frames + (opts.calib_frames if opts.calibration != "none" else 0)
    label_dirs = []
    if opts.save_labels:
        for c in rig.cameras:
            d = os.path.join(out_dir, "labels", c.name)
            os.makedirs(d, exist_ok=True)
            label_dirs.append(d)
    paths = _video_paths(out_dir, rig, "video")
    files.extend(paths)
    with VideoSink(rig, paths, codec=opts.codec) as sink:
        for f in range(n_frames):
            subs = subframe_poses(body, poses, f, opts.blur)
            views = []
            for i in range(len(rig.cameras)):
                img, labels = scene.view(i, subs)
                views.append(to_uint8(img, opts.noise, rng_noise))
                if label_dirs:
                    _write_png(os.path.join(label_dirs[i], f"{f:06d}.png"), labels)
            sink.write(views)
            if progress:
                progress(f + 1, total)
    if opts.background_frames > 0:
        paths = _video_paths(out_dir, rig, "background")
        files.extend(paths)
        with VideoSink(rig, paths, codec=opts.codec) as sink:
            for _ in range(opts.background_frames):
                sink.write([to_uint8(scene.empty_view(i), opts.noise, rng_noise) for i in range(len(rig.cameras))])
    n_cal = 0
    if opts.calibration != "none":
        n_cal = _write_calibration(out_dir, rig, opts, rng_calib, files, progress, n_frames, total)
    settings = {k: v for k, v in asdict(opts).items()}
    settings["n_frames"] = n_frames
    settings["fps"] = fps
    settings["size"] = list(settings["size"])
    atomic_write_text(out("simulation.yaml"), "# mvtrack simulate settings (reproduce with the same seed)\n"
                      + yaml.safe_dump(settings, sort_keys=False))
    return SimResult(out_dir, files, n_frames, fps, rig, opts.motion, _peak_speed(body, poses, fps), n_cal)


def _write_png(path: str, img: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(path, img):
        raise OutputError(f"{path}: cannot write the image")


def _floor_board_origin(target, n_cameras: int) -> np.ndarray:
    """(2,) first inner corner of the floor board relative to the volume centre.

    The board lies as :func:`mvtrack.calibsim.floor_board_pose` puts it (x
    along world +x, y along world -y), centred :data:`FLOOR_BOARD_OFFSET`
    towards cam2 (towards cam1 for a single camera).
    """
    x0, y0, x1, y1 = target.squares_extent()
    mid = np.array([(x0 + x1) / 2, -(y0 + y1) / 2])  # board centre in world, corner at 0
    a = 2 * np.pi / n_cameras if n_cameras > 1 else 0.0
    want = FLOOR_BOARD_OFFSET * np.array([np.cos(a), np.sin(a)])
    return want - mid


def make_target(kind: str):
    """The calibration board of ``kind`` (chessboard | charuco), sized for the default rig."""
    from .targets import CharucoTarget, ChessboardTarget

    if kind == "chessboard":
        return ChessboardTarget(CHESSBOARD[0], CHESSBOARD[1])
    squares, square, marker, dictionary = CHARUCO
    return CharucoTarget(squares, square, marker, dictionary)


def _write_calibration(out_dir: str, rig: Rig, opts: SimOptions, rng: np.random.Generator, files: list,
                       progress, done: int, total: int) -> int:
    """calib.avi (or one per camera) of the board moved through the volume, and target.yaml."""
    from . import calibsim
    from .targets import target_to_dict
    from .video import VideoSink

    target = make_target(opts.calibration)
    path = os.path.join(out_dir, "target.yaml")
    atomic_write_text(path, yaml.safe_dump(target_to_dict(target), sort_keys=False))
    files.append(path)
    paths = _video_paths(out_dir, rig, "calib")
    files.extend(paths)
    n = 0
    poses = None
    if opts.floor_board:
        poses = np.concatenate([calibsim.floor_board_pose(target)[None],
                                calibsim.board_poses(rig, target, opts.calib_frames - 1, rng)]) \
            if opts.calib_frames > 1 else calibsim.floor_board_pose(target)[None]
    with VideoSink(rig, paths, codec=opts.codec) as sink:
        for views in calibsim.synthesize_calibration(rig, target, opts.calib_frames, rng, poses=poses,
                                                     noise=max(opts.noise, 0.0)):
            sink.write(views)
            n += 1
            if progress:
                progress(done + n, total)
    return n
