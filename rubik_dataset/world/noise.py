"""Procedural texture primitives: lattice hash, value noise, fractal noise, anti-aliased patterns.

Everything is a pure torch function of world (or surface) coordinates and a pixel
footprint `fp` (metres per pixel on the surface), so every camera sees the same
surface and detail finer than a pixel fades to its mean instead of aliasing:
noise octaves under ~2 pixels are dropped (`fbm`), sharp edges are box-filtered
over the footprint (`cover`, `rect`, `lines`). The hash runs in int32:
multiplication and xor wrap modulo 2**32 and every step keeps only low bits, so
values are bit-identical to an int64 formulation at twice the SIMD width.
"""
from __future__ import annotations

import math

import torch

Tensor = torch.Tensor

_HX, _HY, _HZ = 73856093, 19349663, 83492791


def _seed_term(seed):
    """seed * 2654435761 + 0x5BD1E995 wrapped to int32 (Python int or int tensor)."""
    if isinstance(seed, Tensor):
        return ((seed.long() * 2654435761 + 0x5BD1E995) & 0xFFFFFFFF).to(torch.int32)
    s = (int(seed) * 2654435761 + 0x5BD1E995) & 0xFFFFFFFF
    return s - (1 << 32) if s >= 1 << 31 else s


def _finish(h: Tensor) -> Tensor:
    """Avalanche of the mixed lattice key -> 16-bit integer (int32 tensor)."""
    h = h & 0x7FFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0x7FFFFFFF
    return (h ^ (h >> 16)) & 0xFFFF


def _hash(ix: Tensor, iy: Tensor, iz: Tensor, seed) -> Tensor:
    """Deterministic integer hash of lattice points -> [0, 1]."""
    h = (ix.int() * _HX) ^ (iy.int() * _HY) ^ (iz.int() * _HZ) ^ _seed_term(seed)
    return _finish(h).to(torch.float32) / 65535.0


def hash_cell(ix: Tensor, iy: Tensor, seed, k: int = 0) -> Tensor:
    """A uniform [0,1] random value per integer cell (ix, iy) and object seed."""
    return _hash(ix, iy, torch.full_like(ix, k, dtype=torch.int32), seed)


def value_noise(x: Tensor, y: Tensor, z: Tensor | None, seed) -> Tensor:
    """Smooth value noise in [-1, 1] (2-D when z is None)."""
    xf, yf = torch.floor(x), torch.floor(y)
    fx, fy = x - xf, y - yf
    wx, wy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    # per-axis key terms, shared by the 4 (8) lattice corners: (i + 1) * A == i * A + A mod 2**32
    hx0 = xf.int() * _HX
    hx1 = hx0 + _HX
    hy0 = yf.int() * _HY
    hy1 = hy0 + _HY
    st = _seed_term(seed)
    if z is None:
        keys, wz = [st], None
    else:
        zf = torch.floor(z)
        fz = z - zf
        wz = fz * fz * (3 - 2 * fz)
        hz0 = zf.int() * _HZ
        keys = [hz0 ^ st, (hz0 + _HZ) ^ st]
    out = []
    for kz in keys:
        a0, a1 = hx0 ^ kz, hx1 ^ kz
        h00, h10 = _finish(a0 ^ hy0).float(), _finish(a1 ^ hy0).float()
        h01, h11 = _finish(a0 ^ hy1).float(), _finish(a1 ^ hy1).float()
        a = h00 + (h10 - h00) * wx
        out.append(a + (h01 + (h11 - h01) * wx - a) * wy)
    v = out[0] if wz is None else out[0] + (out[1] - out[0]) * wz
    return v * (2 / 65535.0) - 1


def fbm(x: Tensor, y: Tensor, seed, freq: float, octaves: int, footprint: Tensor,
        z: Tensor | None = None, gain: float = 0.55) -> Tensor:
    """Fractal noise (~[-1, 1]); octaves whose wavelength is under ~2 pixels fade to their mean (0).

    The fade only shrinks with the octave, so each octave is evaluated on the pixels
    where the previous one was still visible (distant pixels stop after a few octaves)."""
    total = torch.zeros_like(x)
    norm = sum(gain ** k for k in range(octaves))
    half_inv_fp = 0.5 / footprint.clamp_min(1e-6)
    amp = 1.0
    c, s = math.cos(0.61), math.sin(0.61)  # rotate each octave: no axis-aligned lattice artefacts
    sel = None  # indices into the full arrays once compacted
    for k in range(octaves):
        fade = (half_inv_fp / freq - 1.0).clamp(0, 1)
        live = fade > 0
        n_live = int(live.sum())
        if n_live == 0:
            break
        if n_live < 0.8 * len(fade):  # compact to the pixels that still see this octave
            idx = torch.nonzero(live)[:, 0]
            x, y, fade, half_inv_fp = x[idx], y[idx], fade[idx], half_inv_fp[idx]
            z = None if z is None else z[idx]
            if isinstance(seed, Tensor):
                seed = seed[idx]
            sel = idx if sel is None else sel[idx]
        kseed = seed * 31 + k
        n = value_noise(x * freq, y * freq, None if z is None else z * freq, kseed)
        if sel is None:
            total += (amp / norm) * fade * n
        else:
            total.index_add_(0, sel, (amp / norm) * fade * n)
        x, y = c * x - s * y, s * x + c * y
        freq *= 2.03
        amp *= gain
    return total


# --------------------------------------------------------------------------- anti-aliased patterns
def fade(scale: float | Tensor, fp: Tensor) -> Tensor:
    """Weight of a pattern of size `scale` metres: 1 when it spans >= 3 pixels, 0 under 1."""
    return ((scale / fp.clamp_min(1e-6) - 1.0) / 2.0).clamp(0, 1)


def cover(d: Tensor, fp: Tensor) -> Tensor:
    """Fraction of a pixel (footprint fp) on the positive side of an edge at signed distance d:
    a box-filtered step, so edges are anti-aliased at every distance."""
    return (d / fp.clamp_min(1e-6) + 0.5).clamp(0, 1)


def rect(fu: Tensor, fv: Tensor, half_w, half_h, fp: Tensor) -> Tensor:
    """Coverage of the centred rectangle |fu| < half_w, |fv| < half_h."""
    return cover(half_w - fu.abs(), fp) * cover(half_h - fv.abs(), fp)


def disc(fu: Tensor, fv: Tensor, r, fp: Tensor) -> Tensor:
    """Coverage of the centred disc of radius r."""
    return cover(r - torch.sqrt(fu * fu + fv * fv), fp)


def lines(u: Tensor, period, width, fp: Tensor) -> Tensor:
    """Coverage of lines of `width` every `period` (centred on multiples of period); below
    ~2 pixels per period the pattern fades to its mean width / period."""
    d = torch.remainder(u + period / 2, period) - period / 2
    sharp = cover(width / 2 - d.abs(), fp)
    f = fade(period, fp)
    return sharp * f + (width / period) * (1 - f)


def blobs(n: Tensor, threshold: float, width: float = 0.08) -> Tensor:
    """Soft-thresholded noise: blobs with crisp edges (what a blob detector such as SIFT locks on)."""
    return ((n - threshold) / width).clamp(0, 1)


def glyphs(u: Tensor, v: Tensor, cell_w: float, cell_h: float, seed, fp: Tensor, density: float = 0.45) -> Tensor:
    """Text-like marks: every `cell_w` × `cell_h` character cell holds a random 3×5 bitmap with a
    one-stroke margin, so a sign or a number plate reads as a string of distinct letters;
    fades to the mean ink where a stroke is under ~1.5 pixels."""
    cu, cv = torch.floor(u / cell_w), torch.floor(v / cell_h)
    su = (u / cell_w - cu) * 4.0  # 3 strokes + 1 spacing
    sv = (v / cell_h - cv) * 6.0  # 5 strokes + 1 spacing
    iu, iv = torch.floor(su), torch.floor(sv)
    inside = (iu < 3) & (iv < 5)
    bit = hash_cell(cu * 16 + iu, cv * 8 + iv, seed, 3) < density
    ink = (bit & inside).float()
    f = fade(1.5 * cell_w / 4.0, fp)
    return ink * f + density * 0.5 * (1 - f)


def smooth01(x: Tensor) -> Tensor:
    x = x.clamp(0, 1)
    return x * x * (3 - 2 * x)
