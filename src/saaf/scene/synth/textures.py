"""Procedural textures (uint8 RGB [H, W, 3]) for objects that have no photo texture.

Row 0 of each array is the *top* of the image, i.e. texture coordinate v = 1 (OBJ convention, which
pybullet follows). Every texture has some seeded fine-scale variation: a Gaussian-splat fit and a
class-agnostic segmenter both need texture, and flat colours would make look-alikes trivially separable
only by hue.
"""

from __future__ import annotations

import numpy as np

RGB = tuple[float, float, float]  # linear 0..1 colour
HW = tuple[int, int]  # a texture's (height, width) in pixels


def _rgb(color: RGB) -> np.ndarray:
    return np.asarray(color, np.float64).reshape(1, 1, 3)


def smooth_noise(shape: HW, rng: np.random.Generator, scale: int = 8) -> np.ndarray:
    """[H, W] value noise in [-1, 1]: a coarse random grid upsampled bilinearly (wraps around in u)."""
    h, w = shape
    gh, gw = max(2, h // scale), max(2, w // scale)
    g = rng.uniform(-1, 1, (gh + 1, gw + 1))
    g[:, -1] = g[:, 0]
    y = np.linspace(0, gh, h, endpoint=False)
    x = np.linspace(0, gw, w, endpoint=False)
    y0, x0 = np.floor(y).astype(int), np.floor(x).astype(int)
    fy, fx = (y - y0)[:, None], (x - x0)[None, :]
    a = g[y0][:, x0]
    b = g[y0][:, x0 + 1]
    c = g[y0 + 1][:, x0]
    d = g[y0 + 1][:, x0 + 1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def _finish(img: np.ndarray) -> np.ndarray:
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def mottled(
    color: RGB, rng: np.random.Generator, size: HW = (128, 256), amount: float = 0.12, speckle: float = 0.05
) -> np.ndarray:
    """A colour with soft blotches and fine speckles (fruit skin, plastic, bread crust)."""
    base = _rgb(color)
    n = 0.6 * smooth_noise(size, rng, 16) + 0.4 * smooth_noise(size, rng, 4)
    s = rng.normal(0, 1, size)
    img = base * (1 + amount * n[..., None]) + speckle * s[..., None] * base
    return _finish(img)


def apple_skin(color: RGB, rng: np.random.Generator, size: HW = (128, 256)) -> np.ndarray:
    """Apple skin with vertical streaks and lenticel dots; the top band (v > 0.9) is a brown stem."""
    h, w = size
    img = mottled(color, rng, size, 0.15, 0.03).astype(np.float64) / 255.0
    streak = smooth_noise((8, w), rng, 1)
    streak = np.repeat(streak, h // 8 + 1, axis=0)[:h]
    img *= 1 + 0.1 * streak[..., None]
    dots = rng.random(size) < 0.01
    img[dots] = np.clip(img[dots] * 1.5 + 0.15, 0, 1)
    stem_rows = int(h * 0.1)
    img[:stem_rows] = _rgb((0.35, 0.22, 0.1)) * (1 + 0.2 * smooth_noise((stem_rows, w), rng, 4)[..., None])
    return _finish(img)


def banded(
    bands: list[tuple[float, RGB]], rng: np.random.Generator, size: HW = (256, 128), amount: float = 0.06
) -> np.ndarray:
    """Horizontal bands for lathe meshes: ``bands`` = [(v_top, colour), ...] from v = 0 upwards."""
    h, w = size
    v = 1.0 - (np.arange(h) + 0.5) / h
    img = np.zeros((h, w, 3))
    lo = 0.0
    for top, color in bands:
        rows = (v >= lo) & (v < top + 1e-9)
        img[rows] = _rgb(color)
        lo = top
    n = smooth_noise(size, rng, 8)
    img *= 1 + amount * n[..., None]
    return _finish(img)


def label_band(
    base: np.ndarray, v_range: tuple[float, float], color: RGB, rng: np.random.Generator
) -> np.ndarray:
    """Paint a printed label (colour with darker text-like strokes) over rows of ``base`` in ``v_range``."""
    img = base.astype(np.float64) / 255.0
    h, w = img.shape[:2]
    r0, r1 = int(h * (1 - v_range[1])), int(h * (1 - v_range[0]))
    lab = np.broadcast_to(_rgb(color), (r1 - r0, w, 3)).copy()
    strokes = np.zeros((r1 - r0, w), bool)
    for _ in range(6):
        y = rng.integers(r0 + 2, max(r0 + 3, r1 - 4)) - r0
        x0 = rng.integers(0, w - 20)
        strokes[y : y + 3, x0 : x0 + rng.integers(8, 20)] = True
    lab[strokes] *= 0.3
    img[r0:r1] = lab
    return _finish(img)


def wood(rng: np.random.Generator, size: HW = (256, 256), color: RGB = (0.72, 0.55, 0.36)) -> np.ndarray:
    """Wood grain, light by default (the table when robosuite's wood photo is missing)."""
    h, w = size
    y = np.arange(h)[:, None] / h
    warp = 0.01 * smooth_noise(size, rng, 32)
    rings = np.sin((y + warp) * 160.0 + 1.5 * smooth_noise(size, rng, 64))
    base = _rgb(color)
    img = base * (1 + 0.12 * rings[..., None]) * (1 + 0.05 * rng.normal(0, 1, size)[..., None])
    return _finish(img)


def tiles(
    color: RGB, rng: np.random.Generator, size: HW = (256, 256), n: int = 4, grout: RGB = (0.5, 0.5, 0.5)
) -> np.ndarray:
    """Square tiles with grout lines and per-tile shade (floor)."""
    h, w = size
    img = mottled(color, rng, size, 0.08, 0.03).astype(np.float64) / 255.0
    shade = rng.uniform(0.9, 1.1, (n, n))
    ty = (np.arange(h) * n // h)[:, None]
    tx = (np.arange(w) * n // w)[None, :]
    img *= shade[ty, tx][..., None]
    line = max(1, h // (n * 24))
    img[(np.arange(h) % (h // n)) < line] = grout
    img[:, (np.arange(w) % (w // n)) < line] = grout
    return _finish(img)


def checker(a: RGB, b: RGB, rng: np.random.Generator, size: HW = (256, 256), n: int = 16) -> np.ndarray:
    """A woven check (table cloth): two colours in n x n squares with thread-like speckle."""
    h, w = size
    sq = ((np.arange(h)[:, None] * n // h) + (np.arange(w)[None, :] * n // w)) % 2
    img = np.where(sq[..., None] == 0, _rgb(a), _rgb(b))
    img = (
        img
        * (1 + 0.06 * rng.normal(0, 1, size)[..., None])
        * (1 + 0.05 * smooth_noise(size, rng, 8)[..., None])
    )
    return _finish(img)


def marble(color: RGB, vein: RGB, rng: np.random.Generator, size: HW = (256, 256)) -> np.ndarray:
    """Stone with soft veins (a table top): a sine of warped coordinates picks out thin bands."""
    h, w = size
    y, x = np.mgrid[0:h, 0:w] / h
    warp = 2.0 * smooth_noise(size, rng, 32) + 0.7 * smooth_noise(size, rng, 8)
    veins = np.abs(np.sin(6.0 * (x + 0.6 * y) + 3.0 * warp)) ** 8
    img = _rgb(color) * (1 - veins[..., None]) + _rgb(vein) * veins[..., None]
    img *= 1 + 0.03 * rng.normal(0, 1, size)[..., None]
    return _finish(img)


def planks(color: RGB, rng: np.random.Generator, size: HW = (256, 256), n: int = 6) -> np.ndarray:
    """A plank floor: ``n`` boards of wood grain with their own shade and dark joints."""
    h, w = size
    img = wood(rng, size, color).astype(np.float64) / 255.0
    board = np.arange(w)[None, :] * n // w
    img *= rng.uniform(0.85, 1.15, n)[board][..., None]
    img[:, (np.arange(w) % (w // n)) < max(1, w // 128)] *= 0.45
    return _finish(img)


def dimpled(color: RGB, rng: np.random.Generator, size: HW = (128, 256)) -> np.ndarray:
    """A golf ball's dimples: a regular grid of small darker dots on a bright shell."""
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w]
    dots = ((yy % 8 - 4) ** 2 + ((xx + 4 * ((yy // 8) % 2)) % 8 - 4) ** 2) < 5
    img = np.broadcast_to(_rgb(color), (h, w, 3)).copy()
    img[dots] *= 0.82
    img *= 1 + 0.02 * rng.normal(0, 1, size)[..., None]
    return _finish(img)


def ball_pattern(pattern: str, rng: np.random.Generator, size: HW = (128, 256)) -> np.ndarray:
    """Sphere textures (u = longitude, v = latitude): 'tennis' (seam curve), 'basket' (ribs), plain."""
    h, w = size
    lat = (0.5 - (np.arange(h)[:, None] + 0.5) / h) * np.pi
    lon = (np.arange(w)[None, :] + 0.5) / w * 2 * np.pi
    if pattern == "tennis":
        img = mottled((0.8, 0.88, 0.2), rng, size, 0.1, 0.12).astype(np.float64) / 255.0
        seam = np.abs(lat - 0.6 * np.sin(2 * lon)) < 0.06
        img[seam] = (0.95, 0.95, 0.9)
    elif pattern == "basket":
        img = mottled((0.85, 0.42, 0.12), rng, size, 0.06, 0.1).astype(np.float64) / 255.0
        ribs = (np.abs(np.sin(2 * lon)) < 0.05) | (np.abs(lat) < 0.03)
        img[np.broadcast_to(ribs, (h, w))] = (0.1, 0.08, 0.06)
    else:
        raise ValueError(f"unknown ball pattern {pattern!r}")
    return _finish(img)
