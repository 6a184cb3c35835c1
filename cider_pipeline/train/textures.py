"""View-consistent procedural textures for the synthetic scenes.

Every texture is a function of a *3-D point* (in the object's texture frame), not of a
surface parameterisation, so a surface point has the same albedo seen from every camera:

* solid textures (value-noise fBm, stripes, 3-D checkers, colour blobs, near-constant
  "weak" texture, repetitive dots/grids) are evaluated directly at the point;
* a uniform colour (``UniformTexture``, the textureless backgrounds of tabletop scenes) is
  not among the random kinds;
* photo textures are mapped triplanarly (three planar projections blended by the normal).

Each call also gets the *footprint* ``fw`` of the pixel on the surface (texture units per
pixel, per point).  Pattern frequencies finer than about two pixels are faded to their mean
(the classic "clamping" anti-aliasing of procedural shaders), photos are sampled from an
image pyramid at the matching level.  Without it one ray per pixel would alias fine patterns
differently in every view, which would break the photo-consistency the training relies on.

``random_texture(rng, photos=None)`` draws one texture (type, colours, frequencies).
"""
from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np

from ..geometry import qvec_to_rotmat
from ..io.images import is_image_name, read_image

LATTICE = 32  # value-noise lattice size (power of two, periodic)

TEXTURE_KINDS = ("noise", "stripes", "checkers", "blobs", "weak", "repetitive", "photo")


# --- small helpers ----------------------------------------------------------------------------

def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation matrix."""
    return qvec_to_rotmat(rng.normal(size=4))


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def fade(fw: np.ndarray, freq: float) -> np.ndarray:
    """Weight of a pattern of ``freq`` cycles per unit seen with footprint ``fw``.

    1 where one cycle spans >= 5 pixels, 0 where it spans <= 2.5 pixels (patterns near the
    Nyquist limit would not survive bilinear resampling, nor a real lens).
    """
    s = fw * freq
    return np.clip((0.4 - s) / 0.2, 0.0, 1.0)


def random_colour(rng: np.random.Generator, lo: float = 0.05, hi: float = 0.95) -> np.ndarray:
    return rng.uniform(lo, hi, 3)


def luminance(c) -> float:
    c = np.asarray(c)
    return float(0.299 * c[..., 0] + 0.587 * c[..., 1] + 0.114 * c[..., 2])


def contrasting_colours(rng: np.random.Generator, n: int, min_diff: float = 0.2) -> list:
    """``n`` colours whose luminances differ by at least ``min_diff`` from the first."""
    cols = [random_colour(rng)]
    for _ in range(n - 1):
        for _try in range(20):
            c = random_colour(rng)
            if abs(luminance(c) - luminance(cols[0])) >= min_diff:
                break
        cols.append(c)
    return cols


def value_noise(lattice: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Trilinearly (smoothstep) interpolated value noise of a periodic lattice, in [0, 1]."""
    S = lattice.shape[0]
    m = S - 1
    pf = np.floor(p)
    f = p - pf
    i = pf.astype(np.int64) & m
    i1 = (i + 1) & m
    w = f * f * (3.0 - 2.0 * f)
    flat = lattice.ravel()
    x0, y0, z0 = i[:, 0] * S * S, i[:, 1] * S, i[:, 2]
    x1, y1, z1 = i1[:, 0] * S * S, i1[:, 1] * S, i1[:, 2]
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
    c00 = flat[x0 + y0 + z0] * (1 - wx) + flat[x1 + y0 + z0] * wx
    c10 = flat[x0 + y1 + z0] * (1 - wx) + flat[x1 + y1 + z0] * wx
    c01 = flat[x0 + y0 + z1] * (1 - wx) + flat[x1 + y0 + z1] * wx
    c11 = flat[x0 + y1 + z1] * (1 - wx) + flat[x1 + y1 + z1] * wx
    c0 = c00 * (1 - wy) + c10 * wy
    c1 = c01 * (1 - wy) + c11 * wy
    return c0 * (1 - wz) + c1 * wz


class Noise:
    """Band-limited fBm of value noise: ``__call__(p, fw)`` in about [0, 1], mean 0.5."""

    def __init__(self, rng: np.random.Generator, freq: float, octaves: int = 5,
                 persistence: float = 0.5, contrast: float = 1.8):
        self.lattice = rng.random((LATTICE,) * 3, dtype=np.float32).astype(np.float64)
        self.freq = float(freq)
        self.octaves = int(octaves)
        self.persistence = float(persistence)
        self.contrast = float(contrast)
        self.rots = [random_rotation(rng) for _ in range(self.octaves)]
        self.offsets = [rng.uniform(0, LATTICE, 3) for _ in range(self.octaves)]

    def __call__(self, p: np.ndarray, fw: np.ndarray | None = None) -> np.ndarray:
        out = np.zeros(len(p))
        amp, total, freq = 1.0, 0.0, self.freq
        for o in range(self.octaves):
            a = amp if fw is None else amp * fade(fw, freq)
            if fw is None or np.any(a > 0):
                n = value_noise(self.lattice, (p @ self.rots[o].T) * freq + self.offsets[o])
                out += a * (n - 0.5)
            total += amp
            amp *= self.persistence
            freq *= 2.0
        return np.clip(0.5 + self.contrast * out / total, 0.0, 1.0)


def _lerp_colours(v: np.ndarray, colours: list) -> np.ndarray:
    """Map v in [0, 1] through a piecewise-linear colour ramp."""
    cols = np.asarray(colours, dtype=np.float64)
    k = len(cols) - 1
    x = np.clip(v, 0, 1) * k
    i = np.minimum(np.floor(x).astype(np.int64), k - 1)
    f = (x - i)[:, None]
    return cols[i] * (1 - f) + cols[i + 1] * f


# --- textures ---------------------------------------------------------------------------------

class Texture:
    """Albedo as a function of texture-frame points ``p`` (N,3), normals ``n`` (N,3) and the
    pixel footprint ``fw`` (N,) in texture units.  Returns (N,3) RGB in [0, 1]."""

    kind = "base"

    def __init__(self, rng: np.random.Generator, detail: float = 0.0):
        self.detail = float(detail)
        self.detail_noise = Noise(rng, freq=rng.uniform(8, 20), octaves=3) if detail > 0 else None

    def pattern(self, p, n, fw) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def __call__(self, p: np.ndarray, n: np.ndarray, fw: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=np.float64)
        fw = np.asarray(fw, dtype=np.float64)
        rgb = self.pattern(p, n, fw)
        if self.detail_noise is not None:
            d = self.detail_noise(p, fw)
            rgb = rgb * (1.0 + 2.0 * self.detail * (d - 0.5))[:, None]
        return np.clip(rgb, 0.0, 1.0)


class NoiseTexture(Texture):
    kind = "noise"

    def __init__(self, rng):
        super().__init__(rng, detail=rng.uniform(0.0, 0.1))
        self.noise = Noise(rng, freq=rng.uniform(2.0, 8.0), octaves=int(rng.integers(4, 7)),
                           persistence=rng.uniform(0.45, 0.65))
        self.colours = contrasting_colours(rng, int(rng.integers(2, 4)), 0.3)

    def pattern(self, p, n, fw):
        return _lerp_colours(self.noise(p, fw), self.colours)


class StripeTexture(Texture):
    kind = "stripes"

    def __init__(self, rng):
        super().__init__(rng, detail=rng.uniform(0.03, 0.1))
        d = rng.normal(size=3)
        self.direction = d / np.linalg.norm(d)
        self.freq = rng.uniform(2.0, 12.0)
        self.sharpness = rng.uniform(1.0, 8.0)
        self.warp = rng.uniform(0.0, 2.0)
        self.warp_noise = Noise(rng, freq=rng.uniform(0.5, 2.0), octaves=2)
        self.colours = contrasting_colours(rng, 2, 0.3)

    def pattern(self, p, n, fw):
        phase = 2 * np.pi * self.freq * (p @ self.direction)
        if self.warp > 0:
            phase = phase + self.warp * 2 * np.pi * (self.warp_noise(p) - 0.5)
        k = np.clip(np.minimum(self.sharpness, 1.0 / (2 * np.pi * self.freq * fw + 1e-12)), 1.0, None)
        v = np.clip(np.sin(phase) * k, -1, 1) * fade(fw, self.freq)
        return _lerp_colours(0.5 + 0.5 * v, self.colours)


class CheckerTexture(Texture):
    kind = "checkers"

    def __init__(self, rng):
        super().__init__(rng, detail=rng.uniform(0.03, 0.1))
        self.rot = random_rotation(rng)
        self.offset = rng.uniform(0, 1, 3)
        self.freq = rng.uniform(1.5, 8.0)  # cells per unit
        self.sharpness = rng.uniform(3.0, 12.0)
        self.colours = contrasting_colours(rng, 2, 0.3)

    def pattern(self, p, n, fw):
        q = p @ self.rot.T + self.offset
        s = np.prod(np.sin(np.pi * self.freq * q), axis=1)
        k = np.clip(np.minimum(self.sharpness, 0.5 / (np.pi * self.freq * fw + 1e-12)), 1.0, None)
        # a cell is 1/freq wide: one full cycle is two cells
        v = np.clip(s * k, -1, 1) * fade(fw, 0.5 * self.freq)
        return _lerp_colours(0.5 + 0.5 * v, self.colours)


class BlobTexture(Texture):
    """Patches of a few flat colours with smooth random outlines (like paint or camouflage)."""

    kind = "blobs"

    def __init__(self, rng):
        super().__init__(rng, detail=rng.uniform(0.02, 0.08))
        k = int(rng.integers(3, 7))
        freq = rng.uniform(1.0, 4.0)
        self.fields = [Noise(rng, freq=freq, octaves=3, contrast=1.0) for _ in range(k)]
        self.beta = rng.uniform(15.0, 50.0)
        self.freq = freq
        self.colours = np.asarray(contrasting_colours(rng, k, 0.15))

    def pattern(self, p, n, fw):
        f = np.stack([fld(p, fw) for fld in self.fields], axis=1)
        # edge sharpness limited to about a pixel: the fields change ~freq per unit
        beta = np.minimum(self.beta, 1.0 / (self.freq * fw + 1e-12))[:, None]
        w = np.exp(beta * (f - f.max(axis=1, keepdims=True)))
        w /= w.sum(axis=1, keepdims=True)
        return w @ self.colours


class WeakTexture(Texture):
    """Nearly constant colour (contrast 0.5-2 %): the textureless case matching fails on."""

    kind = "weak"

    def __init__(self, rng):
        super().__init__(rng)
        self.colour = random_colour(rng, 0.2, 0.9)
        self.amplitude = rng.uniform(0.005, 0.02)
        self.noise = Noise(rng, freq=rng.uniform(2.0, 10.0), octaves=3)

    def pattern(self, p, n, fw):
        v = self.noise(p, fw)
        return self.colour[None, :] * (1.0 + 2 * self.amplitude * (v - 0.5))[:, None]


class UniformTexture(Texture):
    """One constant colour, not drawn by :func:`random_texture`."""

    kind = "uniform"

    def __init__(self, colour):
        self.detail = 0.0
        self.detail_noise = None
        self.colour = np.asarray(colour, dtype=np.float64).reshape(3)

    def pattern(self, p, n, fw):
        return np.broadcast_to(self.colour, (len(p), 3)).copy()


class RepetitiveTexture(Texture):
    """A fine periodic pattern (dots or grid lines): the ambiguous case of matching."""

    kind = "repetitive"

    def __init__(self, rng):
        super().__init__(rng, detail=rng.uniform(0.0, 0.04))
        self.rot = random_rotation(rng)
        self.offset = rng.uniform(0, 1, 3)
        self.freq = rng.uniform(6.0, 25.0)
        self.style = "dots" if rng.random() < 0.5 else "grid"
        self.size = rng.uniform(0.25, 0.4) if self.style == "dots" else rng.uniform(0.08, 0.2)
        self.colours = contrasting_colours(rng, 2, 0.3)

    def pattern(self, p, n, fw):
        q = (p @ self.rot.T) * self.freq + self.offset
        fr = q - np.floor(q) - 0.5
        w = np.maximum(0.05, 2.0 * fw * self.freq)  # edge width in cells (>= 2 pixels)
        if self.style == "dots":
            r = np.linalg.norm(fr, axis=1)
            v = _smoothstep(self.size + w, self.size - w, r)
        else:
            r = np.min(0.5 - np.abs(fr), axis=1)  # distance to the nearest cell wall
            v = _smoothstep(self.size + w, self.size - w, r)
        a = fade(fw, self.freq)
        mean = 0.3 if self.style == "dots" else 0.4
        v = mean + (v - mean) * a
        return _lerp_colours(v, self.colours)


class PhotoTexture(Texture):
    """A photo crop mapped triplanarly, sampled from an image pyramid by footprint."""

    kind = "photo"

    def __init__(self, rng, image: np.ndarray):
        super().__init__(rng)
        img = image.astype(np.float32) / 255.0
        self.levels = [img]
        while min(self.levels[-1].shape[:2]) > 8:
            self.levels.append(cv2.pyrDown(self.levels[-1]))
        h, w = img.shape[:2]
        self.pixels_per_unit = rng.uniform(0.3, 1.0) * max(h, w)
        self.offsets = rng.uniform(0, max(h, w), (3, 2))
        self.rot = random_rotation(rng)
        self.gain = rng.uniform(0.8, 1.1)

    @staticmethod
    def _sample(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear sampling at pixel coordinates (centres at +0.5), mirror-tiled."""
        h, w = img.shape[:2]
        x = x - 0.5
        y = y - 0.5
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = (x - x0)[:, None]
        fy = (y - y0)[:, None]

        def mirror(i, n):
            i = np.mod(i.astype(np.int64), 2 * n)
            return np.where(i >= n, 2 * n - 1 - i, i)

        xa, xb = mirror(x0, w), mirror(x0 + 1, w)
        ya, yb = mirror(y0, h), mirror(y0 + 1, h)
        top = img[ya, xa] * (1 - fx) + img[ya, xb] * fx
        bot = img[yb, xa] * (1 - fx) + img[yb, xb] * fx
        return top * (1 - fy) + bot * fy

    def _sample_level(self, x, y, lod):
        lo = np.clip(np.floor(lod).astype(np.int64), 0, len(self.levels) - 1)
        hi = np.minimum(lo + 1, len(self.levels) - 1)
        f = np.clip(lod - lo, 0, 1)[:, None]
        out = np.zeros((len(x), 3))
        for L in np.unique(np.concatenate([lo, hi])):
            s = 0.5 ** L
            for sel, wgt in ((lo == L, 1 - f), (hi == L, f)):
                if np.any(sel):
                    out[sel] += wgt[sel] * self._sample(self.levels[L], x[sel] * s, y[sel] * s)
        return out

    def pattern(self, p, n, fw):
        q = (p @ self.rot.T) * self.pixels_per_unit
        nl = np.abs(np.asarray(n, dtype=np.float64) @ self.rot.T) ** 4
        nl /= nl.sum(axis=1, keepdims=True) + 1e-12
        lod = np.log2(np.maximum(fw * self.pixels_per_unit, 1.0))
        out = np.zeros((len(p), 3))
        for axis, (a, b) in enumerate(((1, 2), (0, 2), (0, 1))):
            sel = nl[:, axis] > 1e-3
            if np.any(sel):
                x = q[sel, a] + self.offsets[axis, 0]
                y = q[sel, b] + self.offsets[axis, 1]
                out[sel] += nl[sel, axis, None] * self._sample_level(x, y, lod[sel])
        return out * self.gain


# --- photo library ------------------------------------------------------------------------------

@functools.lru_cache(maxsize=8)
def _list_photos(texture_dir: str) -> tuple[str, ...]:
    root = Path(texture_dir)
    return tuple(sorted(str(p) for p in root.rglob("*") if p.is_file() and is_image_name(p)))


@functools.lru_cache(maxsize=32)
def _load_photo(path: str, max_side: int = 1024) -> np.ndarray:
    img = read_image(path)
    s = max_side / max(img.shape[:2])
    if s < 1:
        img = cv2.resize(img, (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))),
                         interpolation=cv2.INTER_AREA)
    return img


class PhotoLibrary:
    """Random crops of the photos in a folder (read once, cached)."""

    def __init__(self, texture_dir):
        self.paths = _list_photos(str(texture_dir))

    def __len__(self):
        return len(self.paths)

    def random_crop(self, rng: np.random.Generator) -> np.ndarray:
        img = _load_photo(self.paths[int(rng.integers(len(self.paths)))])
        h, w = img.shape[:2]
        size = int(min(h, w, rng.integers(96, 385)))
        y = int(rng.integers(0, h - size + 1))
        x = int(rng.integers(0, w - size + 1))
        return img[y:y + size, x:x + size]


_KIND_WEIGHTS = {"noise": 0.26, "stripes": 0.12, "checkers": 0.12, "blobs": 0.22, "weak": 0.11,
                 "repetitive": 0.08}
_CLASSES = {"noise": NoiseTexture, "stripes": StripeTexture, "checkers": CheckerTexture,
            "blobs": BlobTexture, "weak": WeakTexture, "repetitive": RepetitiveTexture}


def random_texture(rng: np.random.Generator, photos: PhotoLibrary | None = None,
                   kind: str | None = None, photo_probability: float = 0.35) -> Texture:
    """Draw one texture.  ``kind`` forces the type (one of ``TEXTURE_KINDS``)."""
    if kind is None:
        if photos is not None and len(photos) and rng.random() < photo_probability:
            kind = "photo"
        else:
            names = list(_KIND_WEIGHTS)
            w = np.array([_KIND_WEIGHTS[k] for k in names])
            kind = names[int(rng.choice(len(names), p=w / w.sum()))]
    if kind == "photo":
        if photos is None or not len(photos):
            raise ValueError("a photo texture needs a texture folder with images")
        return PhotoTexture(rng, photos.random_crop(rng))
    if kind not in _CLASSES:
        raise ValueError(f"unknown texture kind {kind!r} (one of {', '.join(TEXTURE_KINDS)})")
    return _CLASSES[kind](rng)
