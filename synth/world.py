"""The synthetic street, its conditions and the ray caster: what every ``nightloc-synth`` layout renders.

The scene is a straight street along world +x (z up): textured building facades on both
sides (``y = +-half_width``) with a distinct look per building (colour, window grid, shop sign,
posters, height), a paved road with markings and patches, sky and distance fog. Each image is
ray cast in numpy (one ray per pixel, bilinear texture look-up), so poses a few metres apart
see overlapping facades and poses far apart do not. The reference traversal drives the route
at a regular spacing; each query condition covers the same street once, by default at random
positions with small lateral and heading offsets (or as a drive: forward at a steady speed, the
other way, with stops; :func:`make_frames`), alternate frames in the train and test splits.

Conditions: overcast-reference (database) plus, by default, all nine query conditions:
dawn (low warm sun), dusk (dim, purple), overcast-summer/-winter (tints, winter desaturated),
rain (dark, wet reflective ground, fog, streaks), snow (white ground and sky, flakes, fog),
sun (strong light, cast shadows, blue sky) and night / night-rain (ambient near zero, sodium
street lamps with 1/d^2 fall-off, lit windows, lamp glare, orange cast, sensor noise, blur;
night-rain adds wet-road lamp reflections, droplets and more blur).

Default world (seed 0, 160 px): 40 reference timestamps x 3 cameras, 12 query timestamps per
condition x 9 conditions x 3 cameras (6 train + 6 test per condition), about 4,000 3D points;
written in a few seconds. ``extra_night_test=N`` adds N test frames per night condition (the
demo's 72 night test queries) and leaves every image of the default world as it was.
``quick=True`` (96 px, 16 reference / 4 query timestamps) is for unit tests. Output is
deterministic for a seed (bit-identical files).

The layout writers (:mod:`.robotcar`, :mod:`.aachen`, :mod:`.cmu`) import this module; it
imports none of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from nightloc.runtime.core.conditions import DAY_CONDITIONS, NIGHT_CONDITIONS, REFERENCE_CONDITION

CAMERAS = ("left", "rear", "right")
#: real RobotCar Seasons intrinsics at 1024 x 1024: (fx, fy, cx, cy)
REAL_INTRINSICS = {
    "left": (400.0, 400.0, 500.107605, 511.461426),
    "rear": (400.0, 400.0, 508.222931, 498.187378),
    "right": (400.0, 400.0, 502.503754, 490.259033),
}
REAL_SIZE = 1024
QUERY_CONDITIONS: tuple[str, ...] = (*DAY_CONDITIONS, *NIGHT_CONDITIONS)
PPM = 10.0  # texture pixels per metre
MARGIN = 50.0  # street beyond the route ends (m)


@dataclass
class SynthConfig:
    """Parameters of the synthetic world (all distances in metres)."""

    seed: int = 0
    image_size: int = 160
    n_reference: int = 40
    spacing: float = 2.5
    n_queries: int = 12
    conditions: tuple[str, ...] = QUERY_CONDITIONS
    half_width: float = 6.0
    cam_height: float = 1.5
    lateral_sigma: float = 0.5
    heading_sigma_deg: float = 3.0
    n_wall_points: int = 1600
    n_ground_points: int = 800
    visibility_range: float = 30.0
    #: how the query traversals drive the street (see :func:`make_frames`)
    route: str = "scattered"
    #: more held-out (test split) frames per night condition, at random places on the street,
    #: after the default ones (which stay bit-identical): a denser night score (nightloc-demo)
    extra_night_test: int = 0
    jpeg_quality: int = 92
    extra: dict = field(default_factory=dict)

    @classmethod
    def quick(cls, seed: int = 0) -> SynthConfig:
        return cls(
            seed=seed, image_size=96, n_reference=16, n_queries=4, n_wall_points=600, n_ground_points=300
        )


# -- camera rig -------------------------------------------------------------------------------------


def intrinsics(cam: str, size: int) -> tuple[float, float, float, float]:
    """The real intrinsics of ``cam`` scaled from 1024 px to ``size`` px."""
    s = size / REAL_SIZE
    return tuple(v * s for v in REAL_INTRINSICS[cam])  # type: ignore[return-value]


def extrinsics(cam: str) -> np.ndarray:
    """Camera-to-car ``[R c; 0 1]``; car frame x forward, y left, z up; camera x right, y down, z fwd."""
    down = np.array([0.0, 0.0, -1.0])
    fwd, pos = {
        "rear": (np.array([-1.0, 0.0, 0.0]), [-2.0, 0.0, 0.0]),
        "left": (np.array([0.0, 1.0, 0.0]), [0.0, 0.8, 0.0]),
        "right": (np.array([0.0, -1.0, 0.0]), [0.0, -0.8, 0.0]),
    }[cam]
    T = np.eye(4)
    T[:3, :3] = np.stack([np.cross(down, fwd), down, fwd], axis=1)
    T[:3, 3] = pos
    return T


def car_to_world(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, z]
    return T


# -- the world --------------------------------------------------------------------------------------


@dataclass
class World:
    """Textures, building heights and lamps of the street."""

    x0: float
    length: float
    half_width: float
    wall_albedo: np.ndarray  # (2*Hpx, Xpx, 3): left wall rows, then right wall rows
    wall_albedo_blur: np.ndarray
    wall_emit: np.ndarray  # (2*Hpx, Xpx) lit-window mask for night
    heights: np.ndarray  # (2, Xpx) building height per texture column (left, right)
    ground_albedo: np.ndarray  # (Ypx, Xpx, 3)
    ground_albedo_blur: np.ndarray
    snow_mask: np.ndarray  # (Ypx, Xpx) in [0, 1]
    lamps: np.ndarray  # (M, 3)
    hmax: float = 16.0

    @property
    def hpx(self) -> int:
        return int(self.hmax * PPM)

    def height_at(self, side: np.ndarray, x: np.ndarray) -> np.ndarray:
        col = np.clip(((x - self.x0) * PPM).astype(np.int64), 0, self.heights.shape[1] - 1)
        return self.heights[side, col]


def _hsv(rng: np.random.Generator, s: tuple[float, float], v: tuple[float, float]) -> np.ndarray:
    hsv = np.uint8([[[rng.integers(0, 180), rng.uniform(*s) * 255, rng.uniform(*v) * 255]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255.0


def _facade(rng: np.random.Generator, w: int, hpx: int, height_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One building's facade texture (rows top = hmax) and its lit-window mask."""
    tex = np.empty((hpx, w, 3), np.float32)
    tex[:] = _hsv(rng, (0.15, 0.75), (0.35, 0.9))
    emit = np.zeros((hpx, w), np.float32)
    pattern = rng.integers(0, 4)
    if pattern == 1:  # bricks
        tex[::3] *= 0.8
    elif pattern == 2:  # vertical panels
        step = int(rng.integers(6, 14))
        tex[:, ::step] *= 0.7
    elif pattern == 3:  # bands
        step = int(rng.integers(8, 20))
        for r in range(0, hpx, step):
            tex[r : r + step // 3] *= 0.85
    tex *= 1.0 + rng.normal(0, 0.05, (hpx, w, 1)).astype(np.float32)

    top = int((16.0 - height_m) * PPM)  # row of the roof line
    floor = rng.uniform(2.8, 3.6)
    sp = rng.uniform(1.4, 3.0)
    ww, wh = sp * rng.uniform(0.35, 0.65), floor * rng.uniform(0.35, 0.6)
    glass = _hsv(rng, (0.1, 0.5), (0.08, 0.3))
    frame = np.clip(tex[0, 0] * rng.uniform(1.2, 1.6), 0, 1)
    off = rng.uniform(0.2, sp)
    z = 3.5
    while z + wh < height_m - 0.4:
        r1, r0 = int((16.0 - z) * PPM), int((16.0 - z - wh) * PPM)
        x = off
        while x + ww < w / PPM - 0.2:
            c0, c1 = int(x * PPM), int((x + ww) * PPM)
            tex[r0 - 1 : r1 + 1, c0 - 1 : c1 + 1] = frame
            tex[r0:r1, c0:c1] = glass
            if rng.random() < 0.35:
                emit[r0:r1, c0:c1] = rng.uniform(0.5, 1.0)
            x += sp
        z += floor
    # ground floor: shop sign, shop window, door, posters
    sign = _hsv(rng, (0.6, 1.0), (0.6, 1.0))
    r0, r1 = int((16.0 - 3.2) * PPM), int((16.0 - 2.6) * PPM)
    s0 = int(rng.uniform(0, 0.3) * w)
    s1 = int(s0 + rng.uniform(0.4, 0.7) * w)
    tex[r0:r1, s0:s1] = sign
    for _ in range(int(rng.integers(2, 6))):  # letters
        c = int(rng.integers(s0, max(s0 + 1, s1 - 3)))
        tex[r0 + 1 : r1 - 1, c : c + 2] = sign * 0.3
    if rng.random() < 0.8:
        emit[r0:r1, s0:s1] = 0.6 * rng.random()
    g0, g1 = int(rng.uniform(0.05, 0.4) * w), int(rng.uniform(0.55, 0.95) * w)
    tex[int((16.0 - 2.4) * PPM) : int((16.0 - 0.6) * PPM), g0:g1] = glass * 1.2
    d0 = int(rng.uniform(0.0, 0.85) * w)
    tex[int((16.0 - 2.2) * PPM) :, d0 : d0 + 10] = _hsv(rng, (0.2, 0.8), (0.1, 0.4))
    for _ in range(int(rng.integers(1, 4))):
        pw, ph = int(rng.uniform(0.6, 2.0) * PPM), int(rng.uniform(0.6, 1.6) * PPM)
        pc = int(rng.integers(0, max(1, w - pw)))
        pr = int((16.0 - rng.uniform(0.6, 2.4)) * PPM) - ph
        tex[pr : pr + ph, pc : pc + pw] = _hsv(rng, (0.5, 1.0), (0.5, 1.0))
    tex[:top] = 0.0
    emit[:top] = 0.0
    return np.clip(tex, 0, 1), emit


def build_world(cfg: SynthConfig) -> World:
    rng = np.random.default_rng([cfg.seed, 1])
    length = (cfg.n_reference - 1) * cfg.spacing
    x0 = -MARGIN
    xpx = int((length + 2 * MARGIN) * PPM)
    hpx = int(16.0 * PPM)
    walls = np.zeros((2 * hpx, xpx, 3), np.float32)
    emit = np.zeros((2 * hpx, xpx), np.float32)
    heights = np.zeros((2, xpx), np.float32)
    for side in range(2):
        c = 0
        while c < xpx:
            w = min(int(rng.uniform(5.0, 10.0) * PPM), xpx - c)
            h = float(rng.uniform(5.0, 14.0))
            tex, em = _facade(rng, w, hpx, h)
            gap = int(rng.integers(0, 4))
            if gap:
                tex[:, :gap] *= 0.3
            walls[side * hpx : (side + 1) * hpx, c : c + w] = tex
            emit[side * hpx : (side + 1) * hpx, c : c + w] = em
            heights[side, c : c + w] = h
            c += w
    # ground: asphalt with repair patches and markings, sidewalks with tiles
    ypx = int(2 * cfg.half_width * PPM)
    yy = (np.arange(ypx) + 0.5) / PPM - cfg.half_width
    xx = (np.arange(xpx) + 0.5) / PPM + x0
    lowf = cv2.resize(
        rng.normal(0, 1, (ypx // 10 + 2, xpx // 10 + 2)).astype(np.float32),
        (xpx, ypx),
        interpolation=cv2.INTER_CUBIC,
    )
    ground = np.empty((ypx, xpx, 3), np.float32)
    ground[:] = 0.27 + 0.04 * lowf[..., None] + rng.normal(0, 0.03, (ypx, xpx, 1)).astype(np.float32)
    road = np.abs(yy) < cfg.half_width - 2.0
    for _ in range(int(length / 4) + 20):  # patches, manholes, painted marks
        px, py = int(rng.integers(0, xpx)), int(rng.integers(0, ypx))
        kind = rng.integers(0, 3)
        if kind == 0:
            pw, ph = int(rng.integers(8, 40)), int(rng.integers(6, 30))
            ground[py : py + ph, px : px + pw] *= rng.uniform(0.55, 0.8)
        elif kind == 1:
            cv2.circle(ground, (px, py), int(rng.integers(3, 6)), (0.12, 0.12, 0.12), -1)
        else:
            col = (0.85, 0.85, 0.8) if rng.random() < 0.6 else (0.85, 0.7, 0.15)
            pw, ph = int(rng.integers(5, 25)), int(rng.integers(3, 8))
            ground[py : py + ph, px : px + pw] = col
    side_walk = ~road
    ground[side_walk] = 0.5 + 0.05 * lowf[side_walk][..., None]
    tiles = (np.floor(yy * 2)[:, None] + np.floor(xx * 2)[None, :]) % 2 == 0
    ground[side_walk[:, None] & tiles] *= 0.9
    curb = np.abs(np.abs(yy) - (cfg.half_width - 2.0)) < 0.12
    ground[curb] = 0.72
    dash = (np.abs(yy) < 0.08)[:, None] & ((xx % 6.0) < 3.0)[None, :]
    ground[dash] = (0.9, 0.9, 0.85)
    ground = np.clip(ground, 0, 1)
    tracks = np.minimum(np.abs(np.abs(yy) - 1.5), np.abs(np.abs(yy) - 3.5))
    snow = np.clip(0.75 + 0.5 * lowf - np.where(tracks < 0.35, 0.7, 0.0)[:, None], 0, 1)
    snow[side_walk] = np.clip(0.9 + 0.2 * lowf[side_walk], 0, 1)
    lamps = [
        (x, (cfg.half_width - 1.0) * (1 if i % 2 else -1), 5.5)
        for i, x in enumerate(np.arange(x0 + 5.0, x0 + xpx / PPM - 5.0, 14.0))
    ]
    blur = lambda a: cv2.GaussianBlur(a, (0, 0), 2.5)  # noqa: E731
    return World(
        x0,
        length,
        cfg.half_width,
        walls,
        blur(walls),
        emit,
        heights,
        ground,
        blur(ground),
        snow.astype(np.float32),
        np.asarray(lamps),
    )


# -- conditions -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Look:
    """How a condition lights and spoils the image."""

    ambient: float = 0.85
    sun: float = 0.15
    sun_dir: tuple[float, float, float] = (0.3, 0.4, 0.85)
    sky_horizon: tuple[float, float, float] = (0.78, 0.8, 0.83)
    sky_zenith: tuple[float, float, float] = (0.62, 0.66, 0.72)
    fog: float = 90.0
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    saturation: float = 1.0
    gamma: float = 1.0
    gain: float = 1.0
    night: bool = False
    wet: float = 0.0
    snow: float = 0.0
    noise: float = 0.006
    blur: float = 0.0
    streaks: int = 0
    flakes: int = 0


LOOKS: dict[str, Look] = {
    "overcast-reference": Look(),
    "overcast-summer": Look(tint=(1.03, 1.02, 0.92), gain=0.95, sky_horizon=(0.8, 0.8, 0.76)),
    "overcast-winter": Look(tint=(0.93, 0.98, 1.07), saturation=0.6, gain=0.88, fog=60.0),
    "sun": Look(
        ambient=0.32,
        sun=1.1,
        sun_dir=(-0.45, -0.55, 0.7),
        sky_horizon=(0.65, 0.8, 0.97),
        sky_zenith=(0.25, 0.45, 0.9),
        gamma=0.9,
        saturation=1.25,
    ),
    "dawn": Look(
        ambient=0.32,
        sun=0.75,
        sun_dir=(0.9, 0.3, 0.2),
        sky_horizon=(1.0, 0.65, 0.4),
        sky_zenith=(0.35, 0.45, 0.7),
        tint=(1.2, 0.92, 0.7),
        gain=0.85,
    ),
    "dusk": Look(
        ambient=0.28,
        sun=0.25,
        sun_dir=(-0.9, 0.2, 0.12),
        sky_horizon=(0.6, 0.45, 0.6),
        sky_zenith=(0.15, 0.15, 0.35),
        tint=(0.9, 0.82, 1.08),
        gain=0.7,
        fog=70.0,
    ),
    "rain": Look(
        ambient=0.62,
        sun=0.0,
        sky_horizon=(0.55, 0.57, 0.6),
        sky_zenith=(0.42, 0.44, 0.48),
        saturation=0.6,
        gain=0.75,
        wet=0.45,
        fog=38.0,
        blur=0.6,
        streaks=60,
    ),
    "snow": Look(
        ambient=0.92,
        sun=0.05,
        sky_horizon=(0.9, 0.9, 0.92),
        sky_zenith=(0.82, 0.84, 0.88),
        saturation=0.75,
        snow=1.0,
        fog=32.0,
        flakes=160,
        gamma=0.95,
    ),
    "night": Look(
        ambient=0.025,
        sun=0.0,
        sky_horizon=(0.05, 0.05, 0.08),
        sky_zenith=(0.01, 0.01, 0.03),
        fog=1e9,
        tint=(1.15, 0.9, 0.6),
        night=True,
        noise=0.035,
        blur=1.1,
        gain=1.0,
    ),
    "night-rain": Look(
        ambient=0.03,
        sun=0.0,
        sky_horizon=(0.07, 0.06, 0.08),
        sky_zenith=(0.02, 0.02, 0.03),
        fog=1e9,
        tint=(1.1, 0.92, 0.7),
        night=True,
        wet=0.6,
        noise=0.045,
        blur=1.7,
        streaks=40,
        saturation=0.8,
    ),
}


# -- rendering --------------------------------------------------------------------------------------


def camera_rays(cam: str, size: int) -> np.ndarray:
    """Unit ray directions of every pixel of ``cam`` at ``size`` px, in the camera frame (size*size, 3)."""
    fx, fy, cx, cy = intrinsics(cam, size)
    u, v = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def render(
    world: World,
    cam: str,
    T_wc: np.ndarray,
    size: int,
    look: Look,
    rng: np.random.Generator,
    rays: np.ndarray | None = None,
) -> np.ndarray:
    """Ray cast one RGB uint8 image of ``size`` x ``size`` from camera-to-world ``T_wc``."""
    f32 = np.float32
    D = ((rays if rays is not None else camera_rays(cam, size)) @ T_wc[:3, :3].T).astype(f32)
    ox, oy, oz = (float(v) for v in T_wc[:3, 3])
    dx, dy, dz = D[:, 0], D[:, 1], D[:, 2]
    W = world.half_width
    with np.errstate(divide="ignore", invalid="ignore"):
        t_g = np.where(dz < -1e-6, -oz / dz, np.inf).astype(f32)
        side = (dy < 0).astype(np.int64)  # 0: left wall y=+W, 1: right wall y=-W
        t_w = np.where(np.abs(dy) > 1e-6, (np.where(side == 0, W, -W) - oy) / dy, np.inf).astype(f32)
        xw, zw = ox + t_w * dx, oz + t_w * dz
    valid = (t_w > 0) & np.isfinite(t_w) & (zw >= 0)
    valid &= zw <= world.height_at(side, np.where(valid, xw, 0))
    wall = valid & (t_w < t_g)
    ground = ~wall & np.isfinite(t_g)
    sky = ~wall & ~ground
    dist = np.where(wall, t_w, np.where(ground, t_g, f32(0)))
    px, py, pz = ox + dist * dx, oy + dist * dy, oz + dist * dz
    dist2 = dist.reshape(size, size)
    wgt = np.clip(dist2 * f32(1 / 25.0), 0, 1)

    def sample(tex: np.ndarray, blur: np.ndarray | None, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
        mx, my = mx.reshape(size, size), my.reshape(size, size)
        a = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if blur is not None:
            b = cv2.remap(blur, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            w = wgt[..., None] if a.ndim == 3 else wgt
            a = a + (b - a) * w
        return a.reshape(size * size, -1)

    hpx = world.hpx
    wx = np.where(wall, (px - world.x0) * PPM, f32(0)).astype(f32)
    wyy = np.where(wall, (world.hmax - pz) * PPM + side * hpx, f32(0)).astype(f32)
    gx = np.where(ground, (px - world.x0) * PPM, f32(0)).astype(f32)
    gy = np.where(ground, (py + W) * PPM, f32(0)).astype(f32)
    alb_w = sample(world.wall_albedo, world.wall_albedo_blur, wx, wyy)
    alb_g = sample(world.ground_albedo, world.ground_albedo_blur, gx, gy)
    if look.snow > 0:
        m = sample(world.snow_mask, None, gx, gy) * f32(look.snow)
        alb_g = alb_g * (1 - m) + f32(0.93) * m
        ledge = (np.mod(pz, 3.0) < 0.15) & wall
        alb_w[ledge] = 0.9
    if look.wet > 0:
        alb_g = alb_g * f32(1 - 0.5 * look.wet)
    albedo = np.where(wall[:, None], alb_w, alb_g)

    ny = np.where(wall, np.where(side == 0, f32(-1), f32(1)), f32(0))
    nz = ground.astype(f32)
    light = np.full(len(D), look.ambient, f32)
    if look.sun > 0:
        s = np.asarray(look.sun_dir, np.float64)
        s /= np.linalg.norm(s)
        ndl = np.clip(ny * s[1] + nz * s[2], 0, None)
        # cast shadows: follow the sun ray to the wall on its side and compare with its height
        tw = ((W if s[1] > 0 else -W) - py) / s[1]
        zt, xt = pz + tw * s[2], px + tw * s[0]
        shadow = (tw > 1e-3) & (zt < world.height_at(np.full(len(D), 0 if s[1] > 0 else 1), xt))
        light = light + f32(look.sun) * ndl * ~shadow
    light3 = light[:, None]
    col = albedo * light3
    if look.night:
        near = world.lamps[np.abs(world.lamps[:, 0] - ox) < 45]
        acc = np.zeros(len(D), f32)
        for lx, ly, lz in near:
            vx, vy, vz = f32(lx) - px, f32(ly) - py, f32(lz) - pz
            d2 = vx * vx + vy * vy + vz * vz
            ndl = np.clip((ny * vy + nz * vz), 0, None) / np.sqrt(d2 + f32(1e-9))
            acc += ndl / (f32(1.0) + d2 * f32(1 / 16.0))
        col = albedo * (light3 + (f32(2.2) * acc)[:, None] * np.array([1.0, 0.72, 0.38], f32))
        e = sample(world.wall_emit, None, wx, wyy)[:, 0]
        col += (np.where(wall, e, f32(0)) * f32(0.9))[:, None] * np.array([1.0, 0.85, 0.55], f32)
    # sky and fog
    hor, zen = np.asarray(look.sky_horizon, f32), np.asarray(look.sky_zenith, f32)
    el = np.clip(dz * 2.0, 0, 1)[:, None]
    skyc = hor + (zen - hor) * el
    if look.fog < 1e6:
        f = (1.0 - np.exp(-dist / f32(look.fog)))[:, None]
        col = col + (hor - col) * f
    if look.wet > 0 and not look.night:  # wet road mirrors the sky
        col = col + (f32(0.35 * look.wet) * nz)[:, None] * skyc
    col[sky] = skyc[sky]
    img = col.reshape(size, size, 3)

    if look.night:
        img = img + _glare(world, cam, T_wc, size, look.wet)
    if look.streaks:
        img = img + _streaks(rng, size, look.streaks, 0.25 if look.night else 0.12)
    if look.flakes:
        pts = rng.integers(0, size, (look.flakes, 2))
        img[pts[:, 1], pts[:, 0]] = 0.95
    img = img * (np.asarray(look.tint, f32) * f32(look.gain))
    if look.saturation != 1.0:
        g = img.mean(-1, keepdims=True)
        img = g + (img - g) * f32(look.saturation)
    img = np.clip(img, 0, 1)
    if look.gamma != 1.0:
        img = img ** f32(look.gamma)
    if look.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), look.blur * size / 160.0)
    if look.noise > 0:
        shot = np.sqrt(np.clip(img, 0, 1)) * f32(look.noise)
        img = img + rng.standard_normal(img.shape, dtype=f32) * (shot + f32(0.3 * look.noise))
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def _glare(world: World, cam: str, T_wc: np.ndarray, size: int, wet: float) -> np.ndarray:
    """Additive halos around the street lamps visible in the image (+ wet-road reflections)."""
    fx, fy, cx, cy = intrinsics(cam, size)
    R, c = T_wc[:3, :3].T, T_wc[:3, 3]
    pc = (world.lamps - c) @ R.T
    out = np.zeros((size, size, 3), np.float32)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    for X, Y, Z in pc:
        if Z < 0.5 or Z > 45:
            continue
        u, v = fx * X / Z + cx, fy * Y / Z + cy
        r = max(1.0, 1.2 * fx / Z)
        if not (-4 * r < u < size + 4 * r and -4 * r < v < size + 4 * r):
            continue
        d2 = (xx - u) ** 2 + (yy - v) ** 2
        out += (np.exp(-d2 / (2 * r * r)) * 1.3 + np.exp(-d2 / (2 * (4 * r) ** 2)) * 0.15)[
            ..., None
        ] * np.array([1.0, 0.8, 0.5], np.float32)
        if wet > 0:  # a vertical streak on the road below the lamp
            streak = (
                np.exp(-((xx - u) ** 2) / (2 * (1.5 * r) ** 2))
                * (yy > v + 2 * r)
                * np.exp(-np.clip(yy - v, 0, None) / (0.6 * size))
            )
            out += (0.5 * wet * streak)[..., None] * np.array([1.0, 0.7, 0.35], np.float32)
    return out


def _streaks(rng: np.random.Generator, size: int, n: int, strength: float) -> np.ndarray:
    layer = np.zeros((size, size), np.float32)
    for _ in range(n):
        x, y = int(rng.integers(0, size)), int(rng.integers(0, size))
        ln = int(rng.integers(size // 20 + 2, size // 8 + 3))
        cv2.line(layer, (x, y), (x + int(rng.integers(-2, 3)), y + ln), float(rng.uniform(0.3, 1.0)), 1)
    return (cv2.GaussianBlur(layer, (0, 0), 0.7) * strength)[..., None]


# -- poses, points, files ---------------------------------------------------------------------------


@dataclass
class Frame:
    condition: str
    ts: str
    car: np.ndarray  # car-to-world 4x4
    split: str = ""  # "train" / "test" for query frames

    def cam_to_world(self, cam: str) -> np.ndarray:
        return self.car @ extrinsics(cam)


#: how the query traversals drive the street (``SynthConfig.route``)
ROUTES: tuple[str, ...] = ("scattered", "drive", "reverse", "stop-and-go")


def make_frames(cfg: SynthConfig, world: World) -> list[Frame]:
    """The reference traversal (regular spacing) and one query traversal per condition.

    Query routes (``cfg.route``): ``scattered`` (the default) puts the frames at random
    positions with random time gaps (not a drive); ``drive`` drives the street from end to end
    at a steady speed (4-8 m/s, each step within 20 % of the mean step), holding its lane;
    ``reverse`` drives it the other way (the car turned round: its left camera sees the right
    side of the street); ``stop-and-go`` drives forward and waits twice for 3 frames."""
    rng = np.random.default_rng([cfg.seed, 2])
    frames = []
    conds = (REFERENCE_CONDITION, *cfg.conditions)
    for ci, cond in enumerate(conds):
        t = 1417176458000000 + ci * 604_800_000_000 + int(rng.integers(0, 10**9))
        gaps: np.ndarray | None = None  # None: a random gap per frame
        if cond == REFERENCE_CONDITION:
            xs = np.arange(cfg.n_reference) * cfg.spacing
            lat = rng.normal(0, 0.05, len(xs))
            yaw = np.radians(rng.normal(0, 0.5, len(xs)))
        elif cfg.route == "scattered":
            xs = np.sort(rng.uniform(0, world.length, cfg.n_queries))
            lat = np.clip(rng.normal(0, cfg.lateral_sigma, len(xs)), -1.5, 1.5)
            yaw = np.radians(np.clip(rng.normal(0, cfg.heading_sigma_deg, len(xs)), -8, 8))
        else:
            xs, lat, yaw, gaps = _drive(cfg, world, rng)
        for i, (x, y, a) in enumerate(zip(xs, lat, yaw, strict=True)):
            t += int(gaps[i]) if gaps is not None else int(rng.integers(200_000, 900_000)) * 4
            split = "" if cond == REFERENCE_CONDITION else ("train" if i % 2 == 0 else "test")
            frames.append(Frame(cond, f"{t:016d}", car_to_world(x, y, cfg.cam_height, a), split))
    return frames + _extra_night_test(cfg, world, frames)


def _extra_night_test(cfg: SynthConfig, world: World, frames: list[Frame]) -> list[Frame]:
    """``cfg.extra_night_test`` more test frames per night condition, at random places with the
    scattered route's offsets, timed a minute after that condition's last frame (their own
    random stream: the other frames, and so every image of the default world, are unchanged)."""
    if cfg.extra_night_test <= 0:
        return []
    rng = np.random.default_rng([cfg.seed, 6])
    extra = []
    for cond in (c for c in cfg.conditions if c in NIGHT_CONDITIONS):
        t = max(int(f.ts) for f in frames if f.condition == cond) + 60_000_000
        xs = np.sort(rng.uniform(0, world.length, cfg.extra_night_test))
        lat = np.clip(rng.normal(0, cfg.lateral_sigma, len(xs)), -1.5, 1.5)
        yaw = np.radians(np.clip(rng.normal(0, cfg.heading_sigma_deg, len(xs)), -8, 8))
        for x, y, a in zip(xs, lat, yaw, strict=True):
            t += int(rng.integers(200_000, 900_000)) * 4
            extra.append(Frame(cond, f"{t:016d}", car_to_world(x, y, cfg.cam_height, a), "test"))
    return extra


def _drive(
    cfg: SynthConfig, world: World, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x, lateral offset, yaw, time gap in us) of one query drive along the street."""
    n = cfg.n_queries
    stops = 2 if cfg.route == "stop-and-go" and n >= 8 else 0
    moving = n - 3 * stops
    waits = {moving // 3, 2 * moving // 3} if stops else set()
    # the whole street, start to end, each step within 20 % of the mean step
    steps = rng.uniform(0.8, 1.2, max(moving - 1, 1))
    pos = np.concatenate([[0.0], np.cumsum(steps)])[:moving]
    pos = pos * (world.length / pos[-1]) if pos[-1] > 0 else pos
    steps = np.diff(pos, prepend=0.0)
    speed = rng.uniform(4.0, 8.0)
    xs, gaps = [], []
    for i, x in enumerate(pos):
        xs.append(x)
        gaps.append(steps[i] / speed * 1e6 if i else 1e6)
        if i in waits:  # the car waits: the same place, one frame a second
            xs += [x] * 3
            gaps += [1e6] * 3
    xs_a = np.clip(np.asarray(xs[:n]), 0.0, world.length)
    lat = np.clip(np.cumsum(rng.normal(0, cfg.lateral_sigma / 4, n)), -1.5, 1.5)
    yaw = np.radians(np.clip(rng.normal(0, cfg.heading_sigma_deg, n), -8, 8))
    gaps_a = np.round(np.asarray(gaps[:n])).astype(np.int64)
    if cfg.route == "reverse":  # the same drive from the other end: the car turned round
        xs_a = xs_a[::-1].copy()
        gaps_a = np.concatenate([gaps_a[:1], gaps_a[1:][::-1]])
        yaw = yaw + np.pi
    return xs_a, lat, yaw, gaps_a


def make_points(cfg: SynthConfig, world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3D points on the facades and the ground: (xyz, colour uint8, normal)."""
    rng = np.random.default_rng([cfg.seed, 3])
    lo, hi = -cfg.visibility_range * 0.7, world.length + cfg.visibility_range * 0.7
    pts, nrm = [], []
    for side, y in ((0, world.half_width), (1, -world.half_width)):
        x = rng.uniform(lo, hi, cfg.n_wall_points // 2)
        h = world.height_at(np.full(len(x), side), x)
        z = rng.uniform(0.3, 1.0, len(x)) * (h - 0.3)
        pts.append(np.stack([x, np.full(len(x), y), z], 1))
        nrm.append(np.tile([0.0, -1.0 if side == 0 else 1.0, 0.0], (len(x), 1)))
    x = rng.uniform(lo, hi, cfg.n_ground_points)
    y = rng.uniform(-world.half_width + 0.2, world.half_width - 0.2, len(x))
    pts.append(np.stack([x, y, np.zeros(len(x))], 1))
    nrm.append(np.tile([0.0, 0.0, 1.0], (len(x), 1)))
    P, N = np.concatenate(pts), np.concatenate(nrm)
    col = np.empty((len(P), 3))
    wall = N[:, 2] == 0
    side = (N[:, 1] > 0).astype(int)
    wr = ((world.hmax - P[:, 2]) * PPM).astype(int) + side * world.hpx
    c = np.clip(((P[:, 0] - world.x0) * PPM).astype(int), 0, world.wall_albedo.shape[1] - 1)
    col[wall] = world.wall_albedo[np.clip(wr[wall], 0, 2 * world.hpx - 1), c[wall]]
    gr = np.clip(((P[:, 1] + world.half_width) * PPM).astype(int), 0, world.ground_albedo.shape[0] - 1)
    col[~wall] = world.ground_albedo[gr[~wall], c[~wall]]
    return P, (col * 255).round().astype(np.uint8), N


def visibility(
    cfg: SynthConfig, P: np.ndarray, N: np.ndarray, T_wc: np.ndarray, cam: str, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the points an image sees and their (x, y) relative to the principal point."""
    fx, fy, cx, cy = intrinsics(cam, cfg.image_size)
    R, c = T_wc[:3, :3].T, T_wc[:3, 3]
    v = P - c
    pc = v @ R.T
    d = np.linalg.norm(v, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        u, w = fx * pc[:, 0] / pc[:, 2] + cx, fy * pc[:, 1] / pc[:, 2] + cy
    facing = -np.einsum("ij,ij->i", v, N) / np.maximum(d, 1e-9)
    ok = (pc[:, 2] > 0.5) & (d < cfg.visibility_range) & (facing > 0.15)
    ok &= (u >= 0) & (u < cfg.image_size) & (w >= 0) & (w < cfg.image_size)
    ok &= rng.random(len(P)) < 0.85  # detection misses
    idx = np.flatnonzero(ok)
    return idx, np.stack([u[idx] - cx, w[idx] - cy], 1)
