"""Appearance of simulated recordings: body textures, a textured room, shading.

Pure math (numpy), no I/O except :func:`image_texture` reading an image file.

- Body: every part gets a seeded procedural *solid* texture, a function of
  the point in the **part frame** (so the pattern moves with the part):
  clothing-like stripes, plaids, checks, camouflage and dots with strong
  gradients everywhere (a fine fabric noise on top), so optical flow has
  something to measure. :func:`outfit` dresses the 12-part body in a shirt,
  trousers, skin on the hands and head, hair and shoes.
- Background: a static room (:class:`Room`): floor and four walls and a
  ceiling, each with its own pattern, evaluated per pixel by intersecting the
  pixel's ray with the planes in world coordinates.
- Shading: ``flat`` (albedo only) or ``lambert``: ambient plus a directional
  light, with normals interpolated from the part meshes' vertex normals.

Colours are BGR floats in [0, 1].
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .errors import InputError

#: Lattice size of the value-noise hash (a power of two).
NOISE_PERIOD = 256
#: Fine fabric noise: spatial frequency (1/m) and contrast (+-fraction).
FABRIC_FREQ = 30.0
FABRIC_CONTRAST = 0.12
#: Detail finer than this many cycles per pixel fades to its mean (a cheap
#: mip-map: no aliasing shimmer far away); fully faded at twice that.
FADE_CYCLES_PER_PIXEL = 0.25
#: Pattern frequencies (cycles per metre) drawn for clothing.
STRIPE_FREQ = (6.0, 14.0)
CHECK_SIZE = (0.03, 0.07)
CAMO_FREQ = (6.0, 12.0)
DOT_FREQ = (12.0, 22.0)
#: Sharpness of pattern edges (higher: crisper, still anti-aliased by the
#: smooth transfer function).
EDGE_SHARPNESS = 6.0
#: Lambertian lighting: direction towards the light (world), ambient and
#: diffuse weights (ambient + diffuse = 1 for a surface facing the light).
LIGHT_DIR = (0.35, 0.25, 1.0)
AMBIENT = 0.55
DIFFUSE = 0.45
#: Nearest vertex normals blended per point (smooth shading).
NORMAL_NEIGHBOURS = 4
SHADING = ("flat", "lambert")
PATTERNS = ("stripes", "plaid", "checks", "camo", "dots")
#: Room defaults: half-width of the floor (m), wall height (m).
ROOM_HALF = 6.0
ROOM_HEIGHT = 3.2


# ---------------------------------------------------------------------------
# noise


class ValueNoise:
    """Seeded 3D value noise and fractal sums of it (vectorised)."""

    def __init__(self, rng: np.random.Generator):
        self.perm = rng.permutation(NOISE_PERIOD).astype(np.int64)
        self.perm = np.concatenate([self.perm, self.perm])
        self.values = rng.uniform(-1.0, 1.0, NOISE_PERIOD)

    def _hash(self, i, j, k):
        m = NOISE_PERIOD - 1
        p = self.perm
        return self.values[p[p[p[i & m] + (j & m)] + (k & m)] & m]

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N,) in [-1, 1], smooth, unit lattice."""
        p = np.asarray(p, float)
        f = np.floor(p)
        i = f.astype(np.int64)
        t = p - f
        t = t * t * (3 - 2 * t)
        out = 0.0
        for dx in (0, 1):
            wx = t[:, 0] if dx else 1 - t[:, 0]
            for dy in (0, 1):
                wy = t[:, 1] if dy else 1 - t[:, 1]
                for dz in (0, 1):
                    wz = t[:, 2] if dz else 1 - t[:, 2]
                    out = out + wx * wy * wz * self._hash(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz)
        return out

    def fbm(self, p: np.ndarray, octaves: int = 3) -> np.ndarray:
        """(N, 3) -> (N,) fractal sum of ``octaves`` noises, roughly in [-1, 1]."""
        total, amp, norm = 0.0, 1.0, 0.0
        q = np.asarray(p, float)
        for _ in range(octaves):
            total = total + amp * self(q)
            norm += amp
            amp *= 0.5
            q = q * 2.03 + 17.1
        return total / norm


def _edge(s: np.ndarray) -> np.ndarray:
    """Sharp but smooth 0..1 transfer of a signed pattern value."""
    return 0.5 + 0.5 * np.tanh(EDGE_SHARPNESS * s)


def _random_color(rng: np.random.Generator, value=(0.25, 0.95), sat=(0.35, 0.9)) -> np.ndarray:
    """A BGR colour from a random hue, saturation and value."""
    import colorsys

    r, g, b = colorsys.hsv_to_rgb(rng.uniform(0, 1), rng.uniform(*sat), rng.uniform(*value))
    return np.array([b, g, r])


def _contrasting(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) colours whose brightness alternates dark/light (strong gradients)."""
    cols = []
    for k in range(n):
        v = (0.15, 0.45) if k % 2 == 0 else (0.65, 0.98)
        cols.append(_random_color(rng, value=v))
    return np.array(cols)


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


# ---------------------------------------------------------------------------
# solid textures


@dataclass
class SolidTexture:
    """A procedural texture of points in a part frame: ``(N, 3) -> (N, 3)`` BGR in [0, 1].

    ``kind`` one of :data:`PATTERNS` or ``skin``/``plain``; ``colors`` (k, 3);
    ``freq`` cycles per metre (checks: 1 / cell size); ``axes`` (2, 3) unit
    pattern directions; ``noise`` the seeded noise.
    """

    kind: str
    colors: np.ndarray
    freq: float
    axes: np.ndarray
    noise: ValueNoise
    fabric: float = FABRIC_CONTRAST

    def __call__(self, p: np.ndarray, footprint: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) part-frame points -> (N, 3) BGR; ``footprint`` (N,) metres per pixel
        there (detail finer than a pixel fades, see :func:`fade`)."""
        p = np.asarray(p, float).reshape(-1, 3)
        c = self.colors
        n = self.noise
        a = fade(self.freq * (2.0 if self.kind == "plaid" else 1.0), footprint, len(p))
        if self.kind == "stripes":
            s = np.sin(2 * np.pi * (self.freq * (p @ self.axes[0]) + 0.3 * n.fbm(p * 4.0, 2)))
            col = _mix(c[0], c[1], 0.5 + a * (_edge(s) - 0.5))
        elif self.kind == "plaid":
            s1 = np.sin(2 * np.pi * self.freq * (p @ self.axes[0]))
            s2 = np.sin(2 * np.pi * self.freq * (p @ self.axes[1]))
            thin = np.sin(2 * np.pi * 2 * self.freq * (p @ self.axes[0]))
            col = _mix(c[0], c[1], 0.5 + a * (0.5 * (_edge(s1) + _edge(s2)) - 0.5))
            col = _mix(col, c[2], 0.6 * a * _edge(thin - 0.7))
        elif self.kind == "checks":
            s = np.sin(np.pi * self.freq * p[:, 0]) * np.sin(np.pi * self.freq * p[:, 1]) * \
                np.sin(np.pi * self.freq * p[:, 2] + 0.5)
            col = _mix(c[0], c[1], 0.5 + a * (_edge(s * 3.0) - 0.5))
        elif self.kind == "camo":
            v = n.fbm(p * self.freq, 3)
            col = np.where((v < -0.15)[:, None], c[0], np.where((v < 0.15)[:, None], c[1], c[2]))
            col = _mix(col, c[3 % len(c)], _edge((n.fbm(p * self.freq * 1.7 + 5.0, 2) - 0.35) * 2.0))
            col = _mix(c[:3].mean(axis=0) * np.ones_like(col), col, a)
        elif self.kind == "dots":
            q = p * self.freq
            cell = np.floor(q)
            jitter = 0.25 * np.stack([n(cell + 11.0 * k) for k in range(3)], axis=1)
            d = np.linalg.norm(q - cell - 0.5 - jitter, axis=1)
            col = _mix(c[0], c[1], 0.2 + a * (_edge((0.3 - d) * 4.0) - 0.2))
        elif self.kind == "skin":
            col = c[0] * (1.0 + 0.15 * n.fbm(p * 10.0, 3))[:, None]
        else:
            col = np.repeat(c[:1], len(p), axis=0)
        fab = self.fabric * fade(FABRIC_FREQ, footprint, len(p))
        col = col * (1.0 + fab * n.fbm(p * FABRIC_FREQ, 2))[:, None]
        return np.clip(col, 0.0, 1.0)


def fade(freq: float, footprint: np.ndarray | None, n: int) -> np.ndarray:
    """(n,) contrast kept of a pattern of ``freq`` cycles/m where a pixel covers
    ``footprint`` metres: 1 up to :data:`FADE_CYCLES_PER_PIXEL`, 0 from twice that."""
    if footprint is None:
        return np.ones(n)
    cpp = freq * np.asarray(footprint, float)
    return np.clip(2.0 - cpp / FADE_CYCLES_PER_PIXEL, 0.0, 1.0)


def _mix(a, b, t):
    t = np.asarray(t, float)[:, None]
    return (1 - t) * np.asarray(a) + t * np.asarray(b)


def random_texture(rng: np.random.Generator, kind: str | None = None) -> SolidTexture:
    """A clothing texture (random pattern unless ``kind`` is given)."""
    kind = kind or PATTERNS[int(rng.integers(len(PATTERNS)))]
    noise = ValueNoise(rng)
    a0 = _unit(rng)
    a1 = np.cross(a0, _unit(rng))
    a1 /= np.linalg.norm(a1)
    if kind in ("stripes", "plaid"):
        freq = rng.uniform(*STRIPE_FREQ)
    elif kind == "checks":
        freq = 1.0 / rng.uniform(*CHECK_SIZE)
    elif kind == "camo":
        freq = rng.uniform(*CAMO_FREQ)
    elif kind == "dots":
        freq = rng.uniform(*DOT_FREQ)
    else:
        freq = 1.0
    return SolidTexture(kind, _contrasting(rng, 4), float(freq), np.stack([a0, a1]), noise)


def skin_texture(rng: np.random.Generator) -> SolidTexture:
    tones = np.array([[0.55, 0.68, 0.86], [0.42, 0.55, 0.75], [0.30, 0.40, 0.58], [0.20, 0.28, 0.42]])
    c = tones[int(rng.integers(len(tones)))] * rng.uniform(0.92, 1.05)
    return SolidTexture("skin", c[None], 1.0, np.eye(3)[:2], ValueNoise(rng), fabric=0.05)


@dataclass
class RegionTexture:
    """Different textures along a part's z axis: ``bands`` [(z_below, texture)], ``default``.

    A point takes the texture of the first band whose ``z_below`` is above
    its z (e.g. a shoe below the ankle, a hand below the wrist), else
    ``default``; for bands marked ``above`` the test is ``z > z_above``.
    """

    default: Callable
    below: list = field(default_factory=list)
    above: list = field(default_factory=list)

    def __call__(self, p: np.ndarray, footprint: np.ndarray | None = None) -> np.ndarray:
        p = np.asarray(p, float).reshape(-1, 3)
        fp = None if footprint is None else np.asarray(footprint, float)
        out = _call(self.default, p, fp)
        for z, tex in self.below:
            m = p[:, 2] < z
            if m.any():
                out[m] = _call(tex, p[m], None if fp is None else fp[m])
        for z, tex in self.above:
            m = p[:, 2] > z
            if m.any():
                out[m] = _call(tex, p[m], None if fp is None else fp[m])
        return out


def _call(texture, p, footprint):
    """Evaluate a texture, passing the footprint where it takes one."""
    if isinstance(texture, (SolidTexture, RegionTexture)):
        return texture(p, footprint)
    return texture(p)


def image_texture(path: str | os.PathLike, scale: float = 0.5) -> Callable:
    """A texture from an image file wrapped round the part's z axis.

    ``u`` = angle about z, ``v`` = z / ``scale`` (the image repeats every
    ``scale`` metres along the part).
    """
    import cv2

    img = cv2.imread(os.fspath(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{os.fspath(path)}: cannot read the texture image")
    tex = img.astype(np.float32) / 255.0
    h, w = tex.shape[:2]

    def ev(p: np.ndarray, footprint=None) -> np.ndarray:
        p = np.asarray(p, float).reshape(-1, 3)
        u = (np.arctan2(p[:, 1], p[:, 0]) / (2 * np.pi) + 0.5) * (w - 1)
        v = np.mod(p[:, 2] / scale, 1.0) * (h - 1)
        return tex[np.clip(np.rint(v).astype(int), 0, h - 1), np.clip(np.rint(u).astype(int), 0, w - 1)].astype(float)

    return ev


#: Part-frame heights (m) of the hand (below the wrist) and shoe (below the
#: ankle) on the default body's forearm and shin, the hair line on the head.
HAND_Z = -0.255
SHOE_Z = -0.385
HAIR_Z = 0.19


def outfit(body, rng: np.random.Generator, mode: str = "outfit",
           image: str | os.PathLike | None = None) -> list[Callable]:
    """One texture per part (body order).

    ``mode``: ``outfit`` (a shirt on the trunk and arms, trousers on pelvis
    and legs, skin on head and hands, hair, shoes), or ``parts`` (every part
    its own random pattern). ``image``: an image file used for the clothes.
    """
    if mode not in ("outfit", "parts"):
        raise InputError(f"texture mode: expected outfit or parts, got {mode!r}")
    skin = skin_texture(rng)
    hair = SolidTexture("camo", _contrasting(rng, 4) * 0.35, 30.0, np.eye(3)[:2], ValueNoise(rng), fabric=0.2)
    shoe = random_texture(rng, "checks")
    shoe.colors = shoe.colors * 0.6
    if image is not None:
        shirt = trousers = image_texture(image)
    else:
        shirt, trousers = random_texture(rng), random_texture(rng)
    out = []
    for part in body.parts:
        n = part.name
        if mode == "parts" and image is None:
            base = random_texture(rng)
        elif n.startswith(("waist", "thigh", "shin")):
            base = trousers
        else:
            base = shirt
        if n == "head":
            out.append(RegionTexture(skin, above=[(HAIR_Z, hair)]))
        elif n.startswith("forearm"):
            out.append(RegionTexture(base, below=[(HAND_Z, skin)]))
        elif n.startswith("shin"):
            out.append(RegionTexture(base, below=[(SHOE_Z, shoe)]))
        else:
            out.append(base)
    return out


# ---------------------------------------------------------------------------
# shading


class PartNormals:
    """Smooth surface normals of points on a part (part frame), from its mesh."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import trimesh
        from scipy.spatial import cKDTree

        mesh = trimesh.Trimesh(vertices, faces, process=False)
        self.normals = np.asarray(mesh.vertex_normals, float)
        self.tree = cKDTree(np.asarray(vertices, float))

    def __call__(self, p_part: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3) unit normals (inverse-distance blend of the nearest vertices)."""
        k = min(NORMAL_NEIGHBOURS, len(self.normals))
        d, i = self.tree.query(np.asarray(p_part, float), k=k)
        d = np.asarray(d).reshape(len(p_part), k)
        i = np.asarray(i).reshape(len(p_part), k)
        w = 1.0 / np.maximum(d, 1e-6)
        n = np.einsum("nk,nkc->nc", w, self.normals[i])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def lambert(normals_world: np.ndarray, light=LIGHT_DIR, ambient=AMBIENT, diffuse=DIFFUSE) -> np.ndarray:
    """(N, 3) unit normals -> (N,) brightness factors."""
    ldir = np.asarray(light, float)
    ldir = ldir / np.linalg.norm(ldir)
    return ambient + diffuse * np.clip(normals_world @ ldir, 0.0, None)


# ---------------------------------------------------------------------------
# the room


@dataclass
class Room:
    """A box room: floor ``z = 0``, walls at ``|x|, |y| = half``, ceiling ``z = height``.

    Each surface has its own procedural pattern: floor tiles, walls with
    panels and noise, a plain ceiling.
    """

    noise: ValueNoise
    floor_colors: np.ndarray
    wall_colors: np.ndarray
    half: float = ROOM_HALF
    height: float = ROOM_HEIGHT
    tile: float = 0.5
    shading: str = "lambert"

    @staticmethod
    def random(rng: np.random.Generator, half: float = ROOM_HALF, height: float = ROOM_HEIGHT,
               shading: str = "lambert") -> "Room":
        floor = np.array([_random_color(rng, value=(0.35, 0.6), sat=(0.1, 0.4)),
                          _random_color(rng, value=(0.6, 0.85), sat=(0.1, 0.4))])
        walls = np.array([_random_color(rng, value=(0.45, 0.9), sat=(0.05, 0.5)) for _ in range(6)])
        return Room(ValueNoise(rng), floor, walls, half, height, float(rng.uniform(0.4, 0.7)), shading)

    def colors(self, origin: np.ndarray, dirs: np.ndarray, pixel_angle: float | None = None) -> np.ndarray:
        """Colours (N, 3) seen along rays ``origin + t dirs`` (N, 3) from inside the room.

        ``pixel_angle``: the angle (rad) one pixel subtends, to fade detail
        finer than a pixel (far floor tiles); None: no fading.
        """
        o = np.asarray(origin, float)
        d = np.asarray(dirs, float)
        n = len(d)
        planes = [(2, 0.0), (2, self.height), (0, self.half), (0, -self.half), (1, self.half), (1, -self.half)]
        t_best = np.full(n, np.inf)
        which = np.full(n, -1)
        for k, (ax, val) in enumerate(planes):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (val - o[ax]) / d[:, ax]
            ok = (t > 1e-9) & (t < t_best)
            t_best = np.where(ok, t, t_best)
            which = np.where(ok, k, which)
        hit = o + d * np.where(np.isfinite(t_best), t_best, 0.0)[:, None]
        out = np.zeros((n, 3))
        nz = self.noise
        normals = np.array([[0, 0, 1.0], [0, 0, -1.0], [-1.0, 0, 0], [1.0, 0, 0], [0, -1.0, 0], [0, 1.0, 0]])
        fp = None
        if pixel_angle is not None:
            dn = np.linalg.norm(d, axis=1)
            cos = np.abs(np.sum(d * normals[np.maximum(which, 0)], axis=1)) / np.maximum(dn, 1e-12)
            fp = np.where(np.isfinite(t_best), t_best * dn, 1e3) * pixel_angle / np.maximum(cos, 0.05)
        # floor: tiles with grout and per-tile variation
        m = which == 0
        if m.any():
            q = hit[m, :2] / self.tile
            cell = np.floor(q)
            f = q - cell
            grout = np.minimum(np.minimum(f[:, 0], 1 - f[:, 0]), np.minimum(f[:, 1], 1 - f[:, 1]))
            fm = None if fp is None else fp[m]
            a_tile = fade(1.0 / self.tile, fm, len(q))[:, None]
            a_fine = fade(12.0, fm, len(q))[:, None]
            parity = (cell.sum(axis=1) % 2)[:, None]
            parity = 0.5 + a_tile * (parity - 0.5)
            base = (1 - parity) * self.floor_colors[0] + parity * self.floor_colors[1]
            var = 1.0 + 0.15 * a_tile * nz(np.c_[cell, np.zeros(len(cell))] * 3.7)[:, None] \
                + 0.12 * a_fine * nz.fbm(np.c_[hit[m, :2] * 12.0, np.zeros(m.sum())], 3)[:, None]
            col = base * var
            a_grout = fade(12.5 / self.tile, fm, len(q))[:, None]
            col = np.where((grout < 0.04)[:, None], col * (1.0 - 0.55 * a_grout), col)
            out[m] = col
        # walls: panels and posters
        for k in range(2, 6):
            m = which == k
            if not m.any():
                continue
            ax = planes[k][0]
            u = hit[m, 1] if ax == 0 else hit[m, 0]  # the horizontal coordinate along the wall
            v = hit[m, 2]
            base = self.wall_colors[k - 2]
            panel = np.sin(2 * np.pi * u / 0.8) > 0.92
            poster_cell = np.floor(np.c_[u / 1.3, v / 1.1])
            pv = nz(np.c_[poster_cell, np.full(len(u), k * 7.0)] * 1.3)
            poster = (pv > 0.35) & (v > 0.8) & (v < 2.4)
            fm = None if fp is None else fp[m]
            col = np.tile(base, (len(u), 1)) * (1.0 + 0.18 * fade(6.0, fm, len(u)) *
                                                nz.fbm(np.c_[u * 6.0, v * 6.0, np.full(len(u), k)], 3))[:, None]
            col = np.where(panel[:, None], col * (1.0 - 0.4 * fade(12.0, fm, len(u)))[:, None], col)
            pc = self.wall_colors[(k + 1) % 6] * 0.7 + 0.3 * (0.5 + 0.5 * np.sin(np.c_[u, v, u + v] * 9.0))
            col = np.where(poster[:, None], pc, col)
            out[m] = col
        # ceiling
        m = which == 1
        if m.any():
            out[m] = 0.85 * (1.0 + 0.06 * nz.fbm(np.c_[hit[m, :2] * 3.0, np.ones(m.sum())], 2))[:, None]
        if self.shading == "lambert":
            out = out * lambert(normals[np.maximum(which, 0)])[:, None]
        return np.clip(out, 0.0, 1.0)


def background_image(room: Room, camera) -> np.ndarray:
    """(H, W, 3) BGR float image of the empty room seen by a pinhole ``camera``."""
    w, h = camera.size
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    K = np.asarray(camera.K, float)
    x = (u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    d_cam = np.stack([x.ravel(), y.ravel(), np.ones(w * h)], axis=1)
    d_world = d_cam @ np.asarray(camera.R_world_cam).T
    return room.colors(np.asarray(camera.t_world_cam), d_world, 1.0 / K[0, 0]).reshape(h, w, 3)
