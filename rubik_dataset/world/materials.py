"""Surface appearance of the embedded world: albedo and mirror reflectivity per hit point.

Each material is a pure function of the world position (so every camera sees the
same surface), the surface's object (seed, anchor corner, extent) and the pixel
footprint `fp` (metres per pixel), built from the anti-aliased primitives of
`noise.py`. Detail comes at several scales, as in photographs of streets: facades
(layout of floors, bays, shop fronts; windows with frames, sills, curtains, blinds,
reflections; brick, plaster, concrete or stone at the finest scale; stains, rain
streaks, drainpipes, signs with lettering), roads (asphalt grain, cracks, patches,
manholes, worn markings, stop lines, arrows, kerbs, gutters), sidewalks (paving
patterns per block, covers, stains), vehicles (paint, wheels, lights, plates,
windows), trees, hedges, signs, bins and poster boards. Repetition is what streets
have (bays of windows, bricks) but every window, brick and tile varies, so local
patches stay distinctive. Albedos are display-referred in [0, 1] (render.py
linearises them).
"""
from __future__ import annotations

import torch

from rubik_dataset.world import scene as W
from rubik_dataset.world.noise import blobs, cover, disc, fade, fbm, glyphs, hash_cell, lines, rect, smooth01

Tensor = torch.Tensor


def rgb(r, g, b, like: Tensor) -> Tensor:
    """A linear colour (3,) float32 on `like`'s device (the renderer's too)."""
    return torch.tensor([r, g, b], dtype=torch.float32, device=like.device)


def _mix(a: Tensor, b: Tensor, w: Tensor) -> Tensor:
    """a where w = 0, b where w = 1 (colours (N, 3) or (3,), weights (N,))."""
    return a + (b - a) * w[:, None]


def _palette(colours, index: Tensor, like: Tensor) -> Tensor:
    pal = torch.tensor(colours, dtype=torch.float32, device=like.device)
    return pal[index.long() % len(colours)]


def _rand(seed: Tensor, k: int, a: Tensor | None = None, b: Tensor | None = None) -> Tensor:
    """Uniform [0, 1] per object (seed) and optional integer cell (a, b); k picks the variable."""
    z = torch.zeros_like(seed)
    return hash_cell(seed if a is None else a.long() + 7919 * seed, z if b is None else b.long(), 97, k)


# --------------------------------------------------------------------------- ground
def ground(world: W.World, P: Tensor, fp: Tensor) -> tuple[Tensor, Tensor]:
    """Road, sidewalk or lot albedo (and reflectivity: 0, wet roads in the rain)."""
    x, y = P[:, 0], P[:, 1]
    xs = torch.as_tensor(world.xs, dtype=torch.float32, device=P.device)
    ys = torch.as_tensor(world.ys, dtype=torch.float32, device=P.device)
    ix = (x[:, None] - xs).abs().argmin(-1)
    iy = (y[:, None] - ys).abs().argmin(-1)
    sx, sy = x - xs[ix], y - ys[iy]  # signed offsets from the nearest street centre lines
    dmin = torch.minimum(sx.abs(), sy.abs())
    out = torch.empty_like(P)
    refl = torch.zeros_like(x)
    for cls, fn in ((0, _road), (1, _sidewalk), (2, _lot)):
        sel = dmin < W.ROAD_HALF if cls == 0 else (
            (dmin >= W.ROAD_HALF) & (dmin < W.ROAD_HALF + W.SIDEWALK) if cls == 1 else dmin >= W.ROAD_HALF + W.SIDEWALK)
        r = torch.nonzero(sel)[:, 0]
        if len(r):
            out[r] = fn(x[r], y[r], sx[r], sy[r], ix[r] * 16 + iy[r], fp[r])
    if world.weather == "rain":
        refl = torch.where(dmin < W.ROAD_HALF, 0.18 + 0.1 * fbm(x, y, 17, 0.3, 2, fp).clamp(-1, 1), refl)
        out = out * 0.75
    return out, refl


def _street_frame(x, y, sx, sy):
    """Coordinates in the frame of the nearest street: along it, signed across it, and the
    signed offset from the other (crossing) street's centre line."""
    on_x = sy.abs() < sx.abs()  # nearest street runs along x
    along = torch.where(on_x, x, y)
    across = torch.where(on_x, sy, sx)
    other = torch.where(on_x, sx, sy)
    return on_x, along, across, other


def _road(x, y, sx, sy, block, fp) -> Tensor:
    on_x, along, across, other = _street_frame(x, y, sx, sy)
    a_abs, o_abs = across.abs(), other.abs()
    # asphalt: large tone changes, mid-scale grain, aggregate speckles near the camera
    tone = 0.27 + 0.05 * fbm(x, y, 11, 0.04, 3, fp) + 0.07 * fbm(x, y, 12, 0.9, 4, fp) \
        + 0.09 * fbm(x, y, 13, 7.0, 3, fp)
    tone = tone + 0.16 * blobs(fbm(x, y, 14, 22.0, 2, fp), 0.4, 0.15) - 0.08 * blobs(fbm(x, y, 15, 16.0, 2, fp), 0.45)
    # repaired patches: rectangles of darker, smoother asphalt with crisp seams
    pc, pa = torch.floor(along / 7.0), torch.floor(across / 2.5)
    patch_on = _rand(block, 1, pc, pa) < 0.18
    pu = along - (pc + 0.5) * 7.0
    pv = across - (pa + 0.5) * 2.5
    patch = rect(pu, pv, 1.2 + 2.0 * _rand(block, 2, pc, pa), 0.5 + 0.6 * _rand(block, 3, pc, pa), fp) * patch_on
    tone = tone - 0.07 * patch + 0.04 * patch * fbm(x, y, 16, 3.0, 2, fp)
    # cracks: thin dark lines where a noise field crosses zero; oil stains in the lane centres
    crack_n = fbm(x, y, 18, 0.35, 4, fp)
    crack = (1 - (crack_n.abs() / 0.025).clamp(0, 1)) * fade(0.02, fp) * (fbm(x, y, 19, 0.1, 2, fp) > 0.1)
    stain = blobs(fbm(x, y, 20, 0.45, 3, fp), 0.3, 0.2) * (1 - ((a_abs - W.LANE_WIDTH / 2).abs() / 0.8).clamp(0, 1))
    tone = tone * (1 - 0.45 * crack) * (1 - 0.25 * stain)
    col = tone[:, None] * rgb(1.0, 1.0, 1.03, x)
    # manholes and drain gratings
    mc = torch.floor(along / 16.0)
    m_on = _rand(block, 4, mc, (across > 0).long()) < 0.35
    mu = along - (mc + 0.3 + 0.4 * _rand(block, 5, mc)) * 16.0
    mv = a_abs - (0.8 + 1.8 * _rand(block, 6, mc))
    lid = disc(mu, mv, 0.32, fp) * m_on
    lid_tex = 0.32 + 0.18 * lines(mu + mv, 0.06, 0.02, fp) + 0.08 * (disc(mu, mv, 0.27, fp) - disc(mu, mv, 0.22, fp))
    col = _mix(col, (lid_tex * (1 - 0.3 * disc(mu, mv, 0.05, fp)))[:, None] * rgb(0.95, 0.93, 0.9, x), lid)
    grate = rect(along - (torch.floor(along / 25.0) + 0.5) * 25.0, a_abs - (W.ROAD_HALF - 0.25), 0.4, 0.18, fp)
    col = _mix(col, (0.12 + 0.25 * lines(along, 0.05, 0.02, fp))[:, None] * rgb(1, 1, 1, x), grate)
    # gutter along the kerb
    gutter = cover(a_abs - (W.ROAD_HALF - 0.35), fp)
    g_tone = 0.48 + 0.06 * fbm(x, y, 21, 2.0, 3, fp) - 0.2 * lines(along, 1.5, 0.012, fp)
    col = _mix(col, g_tone[:, None] * rgb(1.0, 0.98, 0.95, x), gutter * (1 - grate))
    # markings, worn: centre dashes, lane edge lines, parking ticks, crosswalks, stop lines, arrows
    wear = ((0.8 + 0.3 * fbm(x, y, 22, 1.5, 3, fp)) * (1 - 0.6 * blobs(fbm(x, y, 23, 9.0, 2, fp), 0.35))).clamp(0, 1)
    away = o_abs > W.ROAD_HALF + 4.4  # markings stop at the crosswalks
    dash = rect(torch.remainder(along, 9.0) - 1.5, across, 1.5, 0.06, fp) * away
    edge = cover(0.06 - (a_abs - W.LANE_WIDTH).abs(), fp) * (o_abs > W.ROAD_HALF + W.SIDEWALK + 1.0)
    tick = rect(torch.remainder(along, 6.0) - 3.0, a_abs - (W.LANE_WIDTH + 1.1), 0.05, 1.1, fp) \
        * (o_abs > W.ROAD_HALF + W.SIDEWALK + 3.0)
    cross_band = (o_abs > W.ROAD_HALF + 0.6) & (o_abs < W.ROAD_HALF + 3.4) & (a_abs < W.ROAD_HALF - 0.3)
    zebra = lines(torch.where(on_x, y, x), 1.2, 0.6, fp) * cross_band
    approach = torch.where(on_x, sx * sy > 0, sx * sy < 0)  # the lane that drives into this intersection
    stop = cover(0.2 - (o_abs - (W.ROAD_HALF + 3.8)).abs(), fp) * approach * (a_abs < W.LANE_WIDTH)
    au, av = o_abs - (W.ROAD_HALF + 12.0), a_abs - W.LANE_WIDTH / 2  # arrow pointing at the intersection
    head = cover(0.5 - av.abs() + 0.6 * au, fp) * cover(-au, fp) * cover(au + 0.9, fp)
    arrow = (head + rect(au - 1.4, av, 1.0, 0.08, fp)).clamp(0, 1) * approach
    paint = (dash + edge + tick + zebra + stop + arrow).clamp(0, 1) * wear
    return _mix(col, rgb(0.86, 0.86, 0.82, x), paint)


_PAVING = ((0.30, 0.30, 0), (0.40, 0.40, 1), (0.60, 0.30, 1), (0.50, 0.50, 0), (0.25, 0.12, 1))


def _sidewalk(x, y, sx, sy, block, fp) -> Tensor:
    on_x, along, across, other = _street_frame(x, y, sx, sy)
    d_curb = across.abs() - W.ROAD_HALF
    style = (_rand(block, 10) * len(_PAVING)).long().clamp(max=len(_PAVING) - 1)
    tw = torch.tensor([p[0] for p in _PAVING], device=x.device)[style]
    th = torch.tensor([p[1] for p in _PAVING], device=x.device)[style]
    bond = torch.tensor([float(p[2]) for p in _PAVING], device=x.device)[style]
    row = torch.floor(d_curb / th)
    a2 = along + bond * 0.5 * tw * torch.remainder(row, 2)
    col_i = torch.floor(a2 / tw)
    tone = _rand(block, 11, col_i, row)
    fu = a2 - (col_i + 0.5) * tw
    fv = d_curb - (row + 0.5) * th
    joint = 1 - rect(fu, fv, tw / 2 - 0.006, th / 2 - 0.006, fp)
    joint = joint * fade(torch.minimum(tw, th), fp) + (1 - fade(torch.minimum(tw, th), fp)) * 0.04
    base = _palette([(0.62, 0.6, 0.57), (0.7, 0.64, 0.58), (0.55, 0.55, 0.56), (0.68, 0.58, 0.5)],
                    (_rand(block, 12) * 4).long(), x)
    shade = 0.82 + 0.3 * (tone - 0.5) * fade(torch.minimum(tw, th), fp) + 0.08 * fbm(x, y, 24, 0.3, 3, fp) \
        + 0.07 * fbm(x, y, 25, 6.0, 3, fp)
    dirt = blobs(fbm(x, y, 26, 0.5, 3, fp), 0.25, 0.15)
    gum = disc(torch.remainder(along, 0.37) - 0.18, torch.remainder(d_curb, 0.29) - 0.14, 0.015, fp) \
        * (hash_cell(torch.floor(along / 0.37), torch.floor(d_curb / 0.29), 27) < 0.12)
    col = base * (shade * (1 - 0.3 * joint) * (1 - 0.25 * dirt) * (1 - 0.5 * gum))[:, None]
    # utility covers: square plates with a diamond tread
    cc = torch.floor(along / 9.0)
    c_on = _rand(block, 13, cc) < 0.3
    cu, cv = along - (cc + 0.5) * 9.0, d_curb - (0.8 + 1.2 * _rand(block, 14, cc))
    plate = rect(cu, cv, 0.3, 0.3, fp) * c_on
    tread = 0.35 + 0.12 * lines(cu + cv, 0.05, 0.015, fp) + 0.12 * lines(cu - cv, 0.05, 0.015, fp)
    col = _mix(col, (tread * (1 - 0.6 * (1 - rect(cu, cv, 0.28, 0.28, fp))))[:, None] * rgb(1, 0.97, 0.92, x), plate)
    # kerb stones: granite blocks with joints along the road edge
    kl = 1.0 + 0.3 * _rand(block, 15)
    k_i = torch.floor(along / kl)
    k_tone = 0.66 + 0.12 * (_rand(block, 16, k_i) - 0.5) + 0.1 * fbm(x, y, 28, 8.0, 2, fp)
    k_tone = k_tone * (1 - 0.35 * lines(along, kl, 0.01, fp)) * (1 - 0.2 * cover(0.02 - (d_curb - 0.28).abs(), fp))
    kerb = cover(0.3 - d_curb, fp)
    return _mix(col, k_tone[:, None] * rgb(0.95, 0.95, 0.97, x), kerb)


def _lot(x, y, sx, sy, block, fp) -> Tensor:
    # grass with dirt patches and clover, at several scales
    mix = (0.6 + 1.2 * fbm(x, y, 31, 0.12, 3, fp)).clamp(0, 1)
    blades = fbm(x, y, 32, 4.0, 5, fp)
    grass = (0.36 + 0.2 * blades + 0.1 * blobs(fbm(x, y, 33, 12.0, 2, fp), 0.3))[:, None] * rgb(0.5, 0.72, 0.32, x)
    grass = grass * (1 + 0.25 * fbm(x, y, 34, 0.5, 2, fp))[:, None]
    dirt = (0.45 + 0.15 * fbm(x, y, 35, 5.0, 4, fp) + 0.15 * blobs(fbm(x, y, 36, 15.0, 2, fp), 0.4))[:, None] \
        * rgb(0.72, 0.62, 0.5, x)
    return _mix(dirt, grass, mix)


# --------------------------------------------------------------------------- facades
_WALLS = {  # style: palette
    "brick": [(0.62, 0.3, 0.22), (0.7, 0.42, 0.3), (0.55, 0.28, 0.24), (0.78, 0.62, 0.45), (0.5, 0.33, 0.28)],
    "plaster": [(0.86, 0.8, 0.66), (0.8, 0.72, 0.62), (0.88, 0.86, 0.8), (0.7, 0.76, 0.74), (0.9, 0.78, 0.62),
                (0.76, 0.68, 0.72)],
    "concrete": [(0.62, 0.62, 0.6), (0.7, 0.68, 0.64), (0.55, 0.56, 0.57)],
    "stone": [(0.78, 0.72, 0.6), (0.72, 0.7, 0.66), (0.82, 0.78, 0.7)],
    "glass": [(0.3, 0.36, 0.42), (0.25, 0.3, 0.3), (0.36, 0.38, 0.44)],
}
_STYLES = tuple(_WALLS)
_FRAMES = [(0.92, 0.92, 0.9), (0.2, 0.2, 0.22), (0.42, 0.3, 0.2), (0.6, 0.62, 0.64), (0.25, 0.32, 0.28)]
_SHOP = [(0.7, 0.12, 0.1), (0.1, 0.25, 0.55), (0.12, 0.4, 0.2), (0.9, 0.75, 0.15), (0.15, 0.15, 0.15),
         (0.85, 0.85, 0.82), (0.55, 0.15, 0.45), (0.9, 0.45, 0.1)]
_CURTAINS = [(0.85, 0.82, 0.75), (0.7, 0.2, 0.2), (0.3, 0.4, 0.6), (0.9, 0.9, 0.9), (0.5, 0.6, 0.4),
             (0.75, 0.6, 0.35)]


def facade(world: W.World, P: Tensor, N: Tensor, seed: Tensor, anchor: Tensor, size: Tensor, fp: Tensor,
           emissive: Tensor) -> tuple[Tensor, Tensor]:
    """Building walls and roofs; `emissive` is filled with lit windows (seen at night)."""
    albedo = torch.empty_like(P)
    refl = torch.zeros_like(fp)
    roof = N[:, 2].abs() > 0.5
    r = torch.nonzero(roof)[:, 0]
    if len(r):
        x, y = P[r, 0], P[r, 1]
        t = 0.4 + 0.08 * fbm(x, y, 54, 0.3, 4, fp[r]) + 0.06 * fbm(x, y, 55, 5.0, 3, fp[r])
        albedo[r] = t[:, None] * rgb(1.0, 0.98, 0.95, P)
    w = torch.nonzero(~roof)[:, 0]
    if len(w):
        face_y = N[w, 1].abs() > N[w, 0].abs()  # the wall faces ±y: it runs along x
        u = torch.where(face_y, P[w, 0] - anchor[w, 0], P[w, 1] - anchor[w, 1])
        width = torch.where(face_y, size[w, 0], size[w, 1])
        e = torch.zeros((len(w), 3), device=P.device)
        albedo[w], refl[w] = _wall(u, P[w, 2], width, anchor[w, 2] + size[w, 2], seed[w], fp[w], e)
        emissive[w] = e
    return albedo, refl


def _brick(u, v, s, fp, n_big, n_fine):
    """Running bond, a tone per brick, mortar joints."""
    bh, bw = 0.075, 0.25
    row = torch.floor(v / bh)
    uu = u + 0.5 * bw * torch.remainder(row, 2)
    ci = torch.floor(uu / bw)
    f = fade(bh, fp)
    mortar = (1 - rect(uu - (ci + 0.5) * bw, v - (row + 0.5) * bh, bw / 2 - 0.006, bh / 2 - 0.006, fp)) * f \
        + 0.12 * (1 - f)
    tone = 0.82 + 0.35 * (hash_cell(ci + 131 * s, row, 58) - 0.5) * f + 0.06 * n_big + 0.1 * n_fine
    return tone * (1 - 0.3 * mortar) + 0.25 * mortar


def _plaster(u, v, s, fp, n_big, n_fine):
    """Render with a fine grain, flaking patches and hairline cracks."""
    flakes = blobs(fbm(u, v, 53, 2.5, 3, fp), 0.35, 0.05)
    cracks = (1 - (fbm(u, v, 57, 0.6, 3, fp).abs() / 0.02).clamp(0, 1)) * fade(0.01, fp)
    return (0.9 + 0.12 * n_big + 0.1 * n_fine) * (1 - 0.12 * flakes) * (1 - 0.3 * cracks)


def _concrete(u, v, s, fp, n_big, n_fine):
    """Panels with joints and a grid of form-tie holes."""
    panel = lines(u, 1.2 + 1.8 * _rand(s, 20), 0.02, fp) + lines(v, 1.5, 0.02, fp)
    ties = disc(torch.remainder(u, 0.6) - 0.3, torch.remainder(v, 0.5) - 0.25, 0.015, fp)
    return (0.9 + 0.12 * n_big + 0.1 * n_fine) * (1 - 0.35 * panel.clamp(0, 1)) * (1 - 0.4 * ties)


def _stone(u, v, s, fp, n_big, n_fine):
    """Large ashlar blocks, a tone per block."""
    row = torch.floor(v / 0.34)
    su = u + 0.3 * torch.remainder(row, 2)
    ci = torch.floor(su / 0.6)
    joint = (1 - rect(su - (ci + 0.5) * 0.6, v - (row + 0.5) * 0.34, 0.295, 0.165, fp)) * fade(0.3, fp)
    return (0.85 + 0.25 * (hash_cell(ci + 71 * s, row, 59) - 0.5) * fade(0.34, fp) + 0.1 * n_fine) * (1 - 0.3 * joint)


def _glass_wall(u, v, s, fp, n_big, n_fine):
    return 0.8 + 0.2 * n_big


def _wall_texture(style: Tensor, base: Tensor, u: Tensor, v: Tensor, s: Tensor, fp: Tensor) -> Tensor:
    """The wall material at its finest scales, each style on its own pixels, modulating `base`."""
    n_big = fbm(u, v, 51, 0.15, 3, fp)
    n_fine = fbm(u, v, 52, 3.0, 5, fp)
    t = torch.empty_like(u)
    for k, fn in enumerate((_brick, _plaster, _concrete, _stone, _glass_wall)):
        r = torch.nonzero(style == k)[:, 0]
        if len(r):
            t[r] = fn(u[r], v[r], s[r], fp[r], n_big[r], n_fine[r])
    return base * t[:, None]


def _wall(u, v, width, top, s, fp, emissive) -> tuple[Tensor, Tensor]:
    style = (_rand(s, 0) * len(_STYLES)).long().clamp(max=len(_STYLES) - 1)
    pal_i = (_rand(s, 1) * 6).long()
    base = torch.stack([_palette(_WALLS[k], pal_i, u) for k in _STYLES], 1)[torch.arange(len(u)), style]
    base = base * (0.9 + 0.2 * _rand(s, 2))[:, None]
    col = _wall_texture(style, base, u, v, s, fp)
    refl = torch.zeros_like(u)
    is_glass = style == _STYLES.index("glass")
    gf = 3.6 + 0.8 * _rand(s, 3)                     # ground floor height
    fh = torch.where(is_glass, 3.6, 2.9 + 0.6 * _rand(s, 4))
    bay = torch.where(is_glass, 1.5, 2.2 + 1.4 * _rand(s, 5))
    ww = bay * torch.where(is_glass, 0.94, 0.38 + 0.22 * _rand(s, 6))
    wh = fh * torch.where(is_glass, 0.7, 0.45 + 0.2 * _rand(s, 7))
    frame_w = 0.05 + 0.05 * _rand(s, 8)
    frame_col = _palette(_FRAMES, (_rand(s, 9) * 5).long(), u)
    # bays start half a bay in from the corner, centred in the facade's width
    n_bays = torch.floor((width - 0.6) / bay).clamp_min(1)
    u0 = (width - n_bays * bay) / 2
    iu = torch.floor((u - u0) / bay)
    upper = v >= gf
    iv = torch.floor((v - gf) / fh)
    fu = u - u0 - (iu + 0.5) * bay
    fv = v - gf - (iv + 0.5) * fh
    in_facade = (iu >= 0) & (iu < n_bays) & upper & (v < top - 1.0)
    # storey bands and the cornice
    band = cover(0.08 - (torch.remainder(v - gf + 0.08, fh) - 0.08).abs(), fp) * upper * (_rand(s, 10) < 0.6)
    cornice = cover(v - (top - 0.55), fp)
    dentil = lines(u, 0.22, 0.1, fp) * cover(v - (top - 0.5), fp) * cover(top - 0.38 - v, fp)
    col = col * (1 + 0.18 * band - 0.1 * cornice - 0.25 * dentil)[:, None]
    # drainpipes near both corners, rain streaks and grime near the ground
    pipe = cover(0.045 - (u - 0.3).abs(), fp) + cover(0.045 - (u - width + 0.3).abs(), fp)
    pipe = pipe.clamp(0, 1) * (_rand(s, 11) < 0.7)
    col = _mix(col, rgb(0.35, 0.35, 0.36, u) * (1 + 0.3 * cover(0.015 - (u - 0.28).abs(), fp))[:, None], pipe)
    streak = blobs(fbm(u * 6.0, v * 0.4, 60, 1.0, 3, fp * 6.0), 0.2, 0.2)
    under_sill = (fu.abs() < ww / 2) & (fv < -wh / 2) & (fv > -wh / 2 - 1.3) & in_facade
    grime = smooth01(1 - v / 0.8) * 0.3 + 0.2 * blobs(fbm(u, v, 61, 0.4, 3, fp), 0.3, 0.2)
    col = col * (1 - 0.22 * streak * under_sill - grime * (~is_glass))[:, None]
    # windows of the upper floors: opening, content, frame, mullions, sill, AC units
    win = rect(fu, fv, ww / 2, wh / 2, fp) * in_facade
    wseed = s * 4099 + iu.long() * 131 + iv.long()
    glass, g_refl, lit = torch.zeros_like(col), torch.zeros_like(u), torch.zeros_like(u)
    wi = torch.nonzero(win > 0)[:, 0]  # what a window shows, only where one is seen
    if len(wi):
        glass[wi], g_refl[wi], lit[wi] = _window_glass(fu[wi], fv[wi], ww[wi], wh[wi], u[wi], v[wi], wseed[wi],
                                                       fp[wi], is_glass[wi])
    frame = (win - rect(fu, fv, ww / 2 - frame_w, wh / 2 - frame_w, fp)).clamp(0, 1)
    two = _rand(s, 12) < 0.6
    mullion = (cover(frame_w / 2 - fu.abs(), fp) * two + cover(frame_w / 2 - (fv - wh * 0.22).abs(), fp)
               * (_rand(s, 13) < 0.5)).clamp(0, 1) * win
    inner = (win - frame).clamp(0, 1) * (1 - mullion)
    col = _mix(col, glass, inner)
    col = _mix(col, frame_col * (0.9 + 0.1 * fbm(u, v, 62, 4.0, 2, fp))[:, None], (frame + mullion).clamp(0, 1))
    refl = refl + g_refl * inner
    emissive += lit[:, None] * inner[:, None] * rgb(1.0, 0.83, 0.55, u)
    sill = rect(fu, fv + wh / 2 + 0.05, ww / 2 + 0.09, 0.05, fp) * in_facade * (~is_glass)
    col = _mix(col, (0.8 + 0.1 * fbm(u, v, 63, 3.0, 2, fp))[:, None] * rgb(0.9, 0.88, 0.84, u), sill)
    col = col * (1 - 0.35 * rect(fu, fv + wh / 2 + 0.13, ww / 2 + 0.09, 0.025, fp) * in_facade * (~is_glass))[:, None]
    ac = rect(fu - ww * 0.2, fv + wh / 2 + 0.45, 0.35, 0.22, fp) * in_facade * (hash_cell(wseed, s, 64) < 0.1)
    ac_tex = 0.75 - 0.3 * lines(fv, 0.035, 0.012, fp) * rect(fu - ww * 0.2 - 0.1, fv + wh / 2 + 0.45, 0.15, 0.15, fp)
    col = _mix(col, ac_tex[:, None] * rgb(0.9, 0.9, 0.88, u), ac)
    # shutters beside the windows of some plaster buildings
    shut = (rect(fu.abs() - ww / 2 - 0.25, fv, 0.22, wh / 2, fp) * in_facade
            * (style == _STYLES.index("plaster")) * (_rand(s, 14) < 0.5))
    shut_col = _palette(_SHOP, (_rand(s, 15) * 8).long(), u) * 0.8
    col = _mix(col, shut_col * (0.75 + 0.25 * lines(fv, 0.06, 0.03, fp))[:, None], shut)
    # balconies (railings) and flower boxes under some windows
    kind = hash_cell(wseed, s, 65)
    rail = rect(fu, fv + wh / 2 - 0.45, ww / 2 + 0.25, 0.5, fp) * in_facade * (kind < 0.14) * (~is_glass)
    bars = (lines(fu, 0.12, 0.025, fp) + cover(0.03 - (fv + wh / 2 - 0.92).abs(), fp)).clamp(0, 1)
    rail_col = _palette(_FRAMES, (hash_cell(wseed, s, 66) * 5).long(), u) * 0.5
    col = _mix(col, rail_col, rail * bars)
    box_ = rect(fu, fv + wh / 2 + 0.12, ww / 2, 0.12, fp) * in_facade * (kind >= 0.14) * (kind < 0.26) * (~is_glass)
    flowers = blobs(fbm(u, v, 67, 9.0, 2, fp), 0.1, 0.15)
    f_col = _mix(rgb(0.2, 0.45, 0.15, u).expand_as(col), _palette(_CURTAINS, (hash_cell(wseed, s, 68) * 6).long(), u),
                 flowers)
    col = _mix(col, f_col, box_)
    # mid-scale weathering with crisp edges, and street-level posters and graffiti
    patch = blobs(fbm(u, v, 59, 0.9, 3, fp), 0.3, 0.06) * (~is_glass)
    col = col * (1 - 0.13 * patch * (2 * _rand(s, 16) - 0.6))[:, None]
    col = _wall_decals(col, u, v, width, gf, s, fp, is_glass)
    # ground floor: shop fronts or doors with windows
    gi = torch.nonzero((v < gf) & (v > -1.0))[:, 0]
    if len(gi):
        e = emissive[gi]
        col[gi], refl[gi] = _ground_floor(col[gi], refl[gi], e, u[gi], v[gi], width[gi], gf[gi], s[gi], fp[gi],
                                          frame_col[gi])
        emissive[gi] = e
    return col, refl


def _wall_decals(col, u, v, width, gf, s, fp, is_glass) -> Tensor:
    """Posters with lettering and graffiti on the walls at street level, each one different."""
    cell = 1.6 + 1.2 * _rand(s, 40)
    ci = torch.floor(u / cell)
    h = [hash_cell(ci + 613 * s, s * 0, 41, k) for k in range(5)]
    fu = u - (ci + 0.5) * cell
    pw, ph = cell * (0.2 + 0.15 * h[1]), 0.35 + 0.3 * h[2]
    pv = v - (1.1 + 0.8 * h[3])
    poster = rect(fu, pv, pw, ph, fp) * (h[0] < 0.22) * (u > 0.5) * (u < width - 0.5) * (~is_glass)
    blocks = hash_cell(torch.floor((fu + pw) / (pw * 0.7)), torch.floor((pv + ph) / (ph * 0.5)) + 11 * ci, 42)
    p_col = _palette(_SHOP, (blocks * 8 + 3 * h[4]).long(), u) * (0.7 + 0.3 * fbm(u, v, 43, 3.0, 2, fp))[:, None]
    p_col = _mix(p_col, rgb(0.95, 0.95, 0.92, u).expand_as(col),
                 glyphs(fu + pw, pv + ph * 0.2, 0.12, 0.17, ci + 97 * s, fp, 0.5) * (pv < ph * 0.55) * (pv > ph * 0.05))
    col = _mix(col, p_col, poster)
    spray = fbm(u * 1.4, v * 2.0, 44, 1.2, 3, fp * 2.0)  # graffiti: one noise for the tag and its outline
    zone = (v < 2.2) * (v > 0.3) * (h[0] >= 0.22) * (h[0] < 0.45) * (~is_glass)
    tag = blobs(spray, 0.25, 0.04) * zone
    outline = blobs(spray, 0.17, 0.04) * zone
    col = _mix(col, rgb(0.08, 0.08, 0.1, u).expand_as(col), outline)
    return _mix(col, _palette(_SHOP, (h[4] * 8).long(), u) * 1.1, tag)


def _window_glass(fu, fv, ww, wh, u, v, wseed, fp, curtain_wall) -> tuple[Tensor, Tensor, Tensor]:
    """What a window shows: a dark room with curtains or blinds, and a reflection of the street."""
    z = torch.zeros_like(wseed)
    h = [hash_cell(wseed, z, 70, k) for k in range(8)]
    room = (0.06 + 0.1 * h[0])[:, None] * rgb(0.9, 0.95, 1.0, u)
    # things inside (lamps, shelves, plants) as blurry blobs
    stuff = blobs(fbm(u + 13.0 * h[1], v, 71, 1.4, 3, fp), 0.25, 0.3)
    room = room * (1 + 2.5 * stuff * h[2])[:, None]
    # curtains drawn in from both sides, or blinds lowered from the top
    cw = ww / 2 * (0.15 + 0.7 * h[3])
    curtain = cover(fu.abs() - (ww / 2 - cw), fp) * (h[4] < 0.55)
    c_col = _palette(_CURTAINS, (h[5] * 6).long(), u) * (0.85 + 0.15 * lines(fu, 0.09, 0.045, fp))[:, None]
    blind_lo = wh / 2 - wh * h[6]
    blind = cover(fv - blind_lo, fp) * (h[4] >= 0.55) * (h[4] < 0.85)
    b_col = (0.75 - 0.25 * lines(fv, 0.05, 0.012, fp))[:, None] * rgb(0.95, 0.93, 0.88, u)
    col = _mix(_mix(room, c_col, curtain), b_col, blind)
    # the street reflected in the pane: streaky, different in every window, stronger on office glass
    refl_tex = 0.25 + 0.25 * fbm(u * 0.7 + 31.0 * h[7], v * 1.5, 72, 0.6, 3, fp * 1.5)
    tint = torch.where(curtain_wall[:, None], rgb(0.55, 0.7, 0.75, u), rgb(0.8, 0.85, 0.9, u))
    k = torch.where(curtain_wall, 0.55, 0.3) * (1 - 0.6 * torch.maximum(curtain, blind))
    col = _mix(col, refl_tex[:, None] * tint, k)
    lit = (h[0] > 0.55).float() * (0.6 + 0.4 * h[1])
    return col, torch.where(curtain_wall, 0.35, 0.15) * (1 - torch.maximum(curtain, blind)), lit


def _ground_floor(col, refl, emissive, u, v, width, gf, s, fp, frame_col) -> tuple[Tensor, Tensor]:
    """Shop fronts (display windows with goods, a glass door, a sign band with lettering) or a
    house front (a panelled door and a barred window), painted over the wall colour `col`."""
    shop = _rand(s, 30) < 0.6
    unit = 3.5 + 3.0 * _rand(s, 31)
    iu = torch.floor(u / unit)
    fu = u - (iu + 0.5) * unit
    useed = s * 977 + iu.long()
    z = torch.zeros_like(useed)
    hu = [hash_cell(useed, z, 80, k) for k in range(8)]
    inside = ((iu >= 0) & (u < width - 0.3) & (fu.abs() < unit / 2 - 0.25)).float()
    sign_lo, sign_hi = gf - 0.95, gf - 0.25
    door_u = (unit / 2 - 0.8) * torch.where(hu[2] < 0.5, -1.0, 1.0)
    door = rect(fu - door_u, v - 1.1, 0.5, 1.1, fp) * inside
    glass_col = (0.1 + 0.1 * hu[5])[:, None] * rgb(0.9, 0.95, 1.0, u)
    # shop: display glass from 0.6 m with goods behind, mullions, the door, the sign band
    display = rect(fu, v - (sign_lo + 0.5) / 2, unit / 2 - 0.3, (sign_lo - 0.7) / 2, fp) * inside * shop * (1 - door)
    goods = blobs(fbm(u * 1.3 + 7.0 * hu[3], v * 1.3, 81, 1.5, 3, fp * 1.3), 0.15, 0.25)
    goods_col = _palette(_SHOP, (hu[4] * 8 + 3 * (goods > 0.5)).long(), u) * (0.2 + 0.6 * goods)[:, None]
    shown = _mix(glass_col, goods_col, goods * 0.8)
    col = _mix(col, shown, display)
    col = _mix(col, frame_col * 0.6, cover(0.03 - (torch.remainder(fu, 1.2) - 0.6).abs(), fp) * display)
    col = _mix(col, glass_col * 1.3, door * shop)
    sign = rect(fu, v - (sign_lo + sign_hi) / 2, unit / 2 - 0.25, (sign_hi - sign_lo) / 2, fp) * inside * shop
    sign_bg = _palette(_SHOP, (hu[0] * 8).long(), u)
    ink = glyphs(u - 0.4 - unit * hu[1] * 0.2, v - sign_lo - 0.12, 0.32, 0.46, useed, fp) \
        * (v > sign_lo + 0.12) * (v < sign_lo + 0.58) * (fu.abs() < unit / 2 - 0.6)
    ink_col = torch.where((sign_bg.sum(-1) > 1.5)[:, None], rgb(0.1, 0.1, 0.12, u), rgb(0.95, 0.95, 0.9, u))
    col = _mix(col, _mix(sign_bg, ink_col, ink), sign)
    # house: a panelled wooden door with a knob, and a barred window
    house = (~shop).float()
    door_col = _palette([(0.35, 0.22, 0.12), (0.15, 0.2, 0.35), (0.5, 0.1, 0.1), (0.2, 0.3, 0.2)],
                        (hu[6] * 4).long(), u)
    panels = rect(torch.remainder(fu - door_u + 0.5, 0.5) - 0.25, torch.remainder(v, 0.55) - 0.28, 0.17, 0.2, fp)
    door_tex = door_col * (0.8 + 0.25 * panels + 0.05 * fbm(u, v, 82, 6.0, 2, fp))[:, None]
    door_tex = _mix(door_tex, rgb(0.8, 0.7, 0.3, u), disc(fu - door_u + 0.35 * torch.sign(door_u), v - 1.0, 0.03, fp))
    col = _mix(col, door_tex, door * house)
    hwin = rect(fu + door_u * 0.3, v - 1.6, 0.55, 0.6, fp) * inside * house
    bars = lines(fu + door_u * 0.3, 0.15, 0.02, fp)
    col = _mix(col, _mix(glass_col, rgb(0.15, 0.15, 0.15, u).expand_as(glass_col), bars), hwin)
    glazed = (display + door * shop + hwin).clamp(0, 1)
    refl = refl * (1 - glazed) + 0.2 * glazed
    emissive += (display * (hu[5] > 0.3))[:, None] * rgb(0.9, 0.8, 0.6, u) * 0.5 + sign[:, None] * sign_bg * 0.4
    return col, refl


# --------------------------------------------------------------------------- vehicles
_PAINT = [(0.72, 0.06, 0.06), (0.08, 0.16, 0.45), (0.88, 0.88, 0.88), (0.06, 0.06, 0.07), (0.45, 0.46, 0.5),
          (0.75, 0.66, 0.2), (0.12, 0.35, 0.22), (0.6, 0.62, 0.66), (0.95, 0.95, 0.95), (0.3, 0.12, 0.08)]


def vehicle(mat: Tensor, P: Tensor, N: Tensor, seed: Tensor, anchor: Tensor, size: Tensor, fp: Tensor
            ) -> tuple[Tensor, Tensor]:
    """Body paint, wheels, lights, plates, windows of cars, vans and buses (scene.VEHICLE_SEED)."""
    rel = seed - W.VEHICLE_SEED
    front = torch.where(rel % 2 == 1, 1.0, -1.0)
    kind = (rel // 2) % 4
    vid = rel // 8
    along_x = size[:, 0] >= size[:, 1]
    centre = anchor + size / 2
    a = torch.where(along_x, P[:, 0] - centre[:, 0], P[:, 1] - centre[:, 1]) * front  # + towards the front
    b = torch.where(along_x, P[:, 1] - centre[:, 1], P[:, 0] - centre[:, 0])
    h = P[:, 2] - anchor[:, 2] - 0.3                                                  # height above the ground
    L = torch.where(along_x, size[:, 0], size[:, 1])
    Wd = torch.where(along_x, size[:, 1], size[:, 0])
    n_long = torch.where(along_x, N[:, 0], N[:, 1]).abs() > 0.5
    glass_box = mat == W.MAT_CAR_GLASS
    side_all = (~n_long) & (N[:, 2].abs() < 0.5)
    side = side_all & (~glass_box)  # the body's sides (wheels, seams, handles)
    is_front = n_long & (torch.where(along_x, N[:, 0], N[:, 1]) * front > 0)
    hg = P[:, 2] - anchor[:, 2]  # height within the glass cabin
    is_bus = kind == 2
    paint = _palette(_PAINT, (hash_cell(vid, vid * 0, 90) * 10).long(), P)
    paint = torch.where(is_bus[:, None], _palette([(0.9, 0.9, 0.88), (0.85, 0.2, 0.15), (0.95, 0.75, 0.1)],
                                                  vid, P), paint)
    # paint: darker low, a bright sky reflection line along the shoulder, panel seams and handles
    col = paint * (0.75 + 0.25 * smooth01(h / 0.9) + 0.04 * fbm(a, h, 91, 3.0, 2, fp))[:, None]
    body_h = size[:, 2] - 0.3
    shoulder = cover(0.03 - (h - (body_h - 0.12)).abs(), fp) * side * (kind == 0)
    col = col * (1 + 0.5 * shoulder)[:, None]
    seam = (cover(0.006 - (a - 0.05 * L).abs(), fp) + cover(0.006 - (a + 0.22 * L).abs(), fp)) * side * (h > 0.3)
    handle = (rect(a - 0.02 * L, h - 0.78, 0.1, 0.025, fp) + rect(a + 0.27 * L, h - 0.78, 0.1, 0.025, fp)) * side
    col = col * (1 - 0.6 * seam.clamp(0, 1) - 0.3 * handle.clamp(0, 1))[:, None]
    sill = cover(0.28 - h, fp) * (~glass_box)
    col = _mix(col, rgb(0.08, 0.08, 0.09, P), sill * 0.8)
    # wheels: tyre, rim with spokes, arch
    wx = torch.where(is_bus, L / 2 - 2.4, L / 2 - 0.85)
    du = torch.minimum((a - wx).abs(), (a + wx).abs())
    dv = h - 0.34
    rr = torch.sqrt(du * du + dv * dv)
    spokes = (torch.remainder(torch.atan2(dv, du) * 5.0 / 6.2832 + 0.5 * (vid % 2), 1.0) < 0.5).float()
    arch = cover(0.44 - rr, fp) * side
    tyre = cover(0.34 - rr, fp) * side
    rim = cover(0.2 - rr, fp) * side
    col = _mix(col, rgb(0.04, 0.04, 0.04, P), arch)
    col = _mix(col, rgb(0.09, 0.09, 0.09, P), tyre)
    col = _mix(col, (0.55 + 0.3 * spokes * fade(0.05, fp) - 0.3 * disc(du, dv, 0.05, fp))[:, None]
               * rgb(0.9, 0.9, 0.92, P), rim)
    # front and back: lights, grille, plate with characters
    ends = n_long & (~glass_box)
    lamp = rect(b.abs() - (Wd / 2 - 0.3), h - torch.where(is_bus, 0.6, 0.72), 0.17, 0.07, fp) * ends
    lamp_col = torch.where(is_front[:, None], rgb(0.95, 0.95, 0.9, P), rgb(0.75, 0.05, 0.04, P))
    grille = rect(b, h - 0.55, Wd * 0.22, 0.1, fp) * is_front * (~glass_box)
    col = _mix(col, (0.1 + 0.1 * lines(h, 0.04, 0.015, fp))[:, None] * rgb(1, 1, 1, P), grille)
    col = _mix(col, lamp_col, lamp)
    plate = rect(b, h - 0.4, 0.26, 0.06, fp) * ends
    plate_ink = glyphs(b + 0.22, h - 0.36, 0.065, 0.1, vid, fp, 0.5) * rect(b, h - 0.4, 0.22, 0.05, fp)
    col = _mix(col, _mix(rgb(0.92, 0.92, 0.88, P).expand_as(col), rgb(0.05, 0.05, 0.1, P).expand_as(col),
                         plate_ink), plate)
    bumper = cover(0.06 - (h - 0.3).abs(), fp) * ends
    col = col * (1 - 0.5 * bumper)[:, None]
    # windows: the car's glass cabin (with pillars), painted windows on vans and buses
    pillar = (cover(0.06 - (a.abs() - (L / 2 - 0.06)).abs(), fp) + cover(0.05 - a.abs(), fp)) * side_all
    pillar = (pillar.clamp(0, 1) + cover(0.07 - (b.abs() - (Wd / 2 - 0.07)).abs(), fp) * n_long).clamp(0, 1)
    win_band = (kind > 0) & (h > body_h - torch.where(is_bus, 1.3, 0.85)) & (h < body_h - 0.15) & (N[:, 2].abs() < 0.5)
    bus_pillar = lines(a, 1.3, 0.12, fp) * is_bus * side
    windowed = (glass_box & (N[:, 2].abs() < 0.5)) | win_band
    g = (0.08 + 0.12 * smooth01(torch.where(glass_box, hg / 0.55, (h - body_h + 0.85) / 0.7))
         + 0.1 * fbm(a, h, 92, 1.0, 2, fp)
         + 0.05 * blobs(fbm(a, h, 93, 3.0, 2, fp), 0.3))
    gcol = g[:, None] * rgb(0.85, 0.92, 1.0, P)
    wmask = windowed.float() * (1 - torch.where(glass_box, pillar, bus_pillar))
    col = _mix(col, gcol, wmask)
    # bus destination display
    dest = rect(b, h - (body_h - 0.3), Wd * 0.3, 0.12, fp) * is_bus * is_front
    col = _mix(col, _mix(rgb(0.05, 0.05, 0.05, P).expand_as(col), rgb(1.0, 0.6, 0.1, P).expand_as(col),
                         glyphs(b + Wd * 0.3, h - body_h + 0.42, 0.1, 0.2, vid, fp, 0.5)), dest)
    refl = 0.12 * (~glass_box) * (N[:, 2].abs() > 0.5) + 0.3 * wmask + 0.05 * (~glass_box)
    return col, refl


# --------------------------------------------------------------------------- other objects
_SIGN_BG = [(0.85, 0.1, 0.1), (0.1, 0.3, 0.7), (0.95, 0.8, 0.1), (0.1, 0.5, 0.25), (0.95, 0.95, 0.95)]


def objects(mat: Tensor, P: Tensor, N: Tensor, seed: Tensor, anchor: Tensor, size: Tensor, fp: Tensor) -> Tensor:
    """Poles, trunks, tree crowns, hedges, signs, bins and poster boards."""
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    col = torch.zeros_like(P)
    ang = torch.atan2(y - anchor[:, 1], x - anchor[:, 0])
    arc = ang * size[:, 0]  # metres around a cylinder
    pole = (0.42 + 0.08 * fbm(arc, z, 63, 1.0, 4, fp) + 0.1 * blobs(fbm(arc, z, 64, 4.0, 2, fp), 0.35))
    sticker = rect(torch.remainder(arc, 0.4) - 0.2, torch.remainder(z, 0.9) - 0.45, 0.04, 0.06, fp) \
        * (hash_cell(torch.floor(arc / 0.4), torch.floor(z / 0.9) + seed, 65) < 0.2) * (z < 2.5)
    pole_col = _mix(pole[:, None] * rgb(1, 1, 1.05, P), rgb(0.9, 0.85, 0.3, P), sticker)
    col = torch.where((mat == W.MAT_POLE)[:, None], pole_col, col)
    bark = 0.28 + 0.1 * fbm(arc * 3.0, z * 0.6, 66, 2.0, 4, fp * 3.0) \
        - 0.1 * blobs(fbm(arc * 4.0, z, 67, 3.0, 2, fp * 4.0), 0.3)
    col = torch.where((mat == W.MAT_TRUNK)[:, None], bark[:, None] * rgb(0.55, 0.42, 0.3, P), col)
    leaves = _foliage(x, y, z, seed, fp)
    col = torch.where((mat == W.MAT_CROWN)[:, None], leaves, col)
    col = torch.where((mat == W.MAT_HEDGE)[:, None], leaves * 0.8, col)
    s = torch.nonzero(mat == W.MAT_SIGN)[:, 0]
    if len(s):
        col[s] = _sign(P[s], N[s], seed[s], anchor[s], size[s], fp[s])
    return col


def _foliage(x, y, z, seed, fp) -> Tensor:
    big = fbm(x, y, 68, 0.8, 2, fp, z=z)
    leaf = fbm(x, y, 69, 9.0, 4, fp, z=z)
    clump = blobs(fbm(x, y, 70, 3.0, 3, fp, z=z), 0.05, 0.2)
    t = 0.2 + 0.12 * big + 0.16 * leaf + 0.14 * clump
    hue = hash_cell(seed, seed * 0, 71)
    return t[:, None] * _mix(rgb(0.45, 0.72, 0.28, x).expand(len(x), 3), rgb(0.6, 0.7, 0.3, x).expand(len(x), 3),
                             hue)


def _sign(P, N, seed, anchor, size, fp) -> Tensor:
    rel = seed - W.SIGN_SEED
    kind, sid = rel % 4, rel // 4
    face_x = N[:, 0].abs() > 0.5
    centre = anchor + size / 2
    fu = torch.where(face_x, P[:, 1] - centre[:, 1], P[:, 0] - centre[:, 0])
    fv = P[:, 2] - centre[:, 2]
    half_w = torch.where(face_x, size[:, 1], size[:, 0]) / 2
    half_h = size[:, 2] / 2
    metal = (0.55 + 0.05 * fbm(fu, fv, 73, 3.0, 2, fp))[:, None] * rgb(1, 1, 1, P)
    face = N[:, 2].abs() < 0.5
    z = torch.zeros_like(sid)
    shape = (hash_cell(sid, z, 74) * 3).long()
    bg = _palette(_SIGN_BG, (hash_cell(sid, z, 75) * 5).long(), P)
    # traffic sign: a round red-ringed sign with numbers, a rectangle with text, or a warning diamond
    r = torch.minimum(half_w, half_h) * 0.95
    ring = disc(fu, fv, r, fp) - disc(fu, fv, r * 0.75, fp)
    round_ = _mix(_mix(metal, rgb(0.95, 0.95, 0.95, P).expand_as(metal), disc(fu, fv, r, fp)),
                  rgb(0.8, 0.08, 0.08, P).expand_as(metal), ring)
    round_ = _mix(round_, rgb(0.05, 0.05, 0.05, P).expand_as(metal),
                  glyphs(fu + r * 0.45, fv + r * 0.3, r * 0.45, r * 0.6, sid, fp, 0.55) * disc(fu, fv, r * 0.6, fp))
    txt = glyphs(fu + half_w, fv + half_h, 0.09, 0.14, sid, fp, 0.5) * rect(fu, fv, half_w - 0.05, half_h - 0.05, fp)
    plate = _mix(bg.expand_as(metal), rgb(0.95, 0.95, 0.95, P).expand_as(metal), txt)
    dia = cover(r - fu.abs() - fv.abs(), fp)
    warn = _mix(metal, _mix(rgb(0.95, 0.8, 0.1, P).expand_as(metal), rgb(0.05, 0.05, 0.05, P).expand_as(metal),
                            cover(r * 0.85 - fu.abs() - fv.abs(), fp) - cover(r * 0.75 - fu.abs() - fv.abs(), fp)),
                dia)
    traffic = torch.where((shape == 0)[:, None], round_, torch.where((shape == 1)[:, None], plate, warn))
    # bin: ribbed body and a label; poster board: framed advert with big letters and colour blocks
    ribs = lines(fu, 0.08, 0.02, fp)
    bin_col = _mix(_palette([(0.15, 0.3, 0.2), (0.3, 0.3, 0.32), (0.1, 0.2, 0.4)], sid, P) * (1 - 0.3 * ribs)[:, None],
                   bg, rect(fu, fv - 0.15, 0.15, 0.1, fp))
    blocks = hash_cell(torch.floor((fu + 1.0) / 0.35), torch.floor((fv + 2.0) / 0.5) + 7 * sid, 76)
    ad = _palette(_SHOP, (blocks * 8).long(), P) * (0.6 + 0.4 * fbm(fu, fv, 77, 2.0, 2, fp).abs())[:, None]
    ad = _mix(ad, rgb(0.97, 0.97, 0.95, P).expand_as(ad),
              glyphs(fu + half_w, fv - 0.2, 0.16, 0.24, sid, fp, 0.5) * (fv > 0.25) * (fv < 0.7))
    board = _mix(rgb(0.2, 0.2, 0.22, P).expand_as(ad), ad, rect(fu, fv - 0.25, half_w - 0.08, 0.75, fp))
    col = torch.where((kind == 0)[:, None], traffic, torch.where((kind == 1)[:, None], bin_col, board))
    return torch.where(face[:, None], col, metal)
