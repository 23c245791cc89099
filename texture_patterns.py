"""The ten procedural texture generators of textures.py: one numpy generator per DTD class of Fig. 4,
seeded by (class, index) only, so the same (class, index, size) always gives the same bytes.

Note: these stand in for DTD's photographs, which cannot be downloaded offline; they keep the class
structure of the paper's split, not DTD's photographic variety.
"""
import colorsys

import numpy as np

from util import InputError

TRAIN_CLASSES = ('banded', 'blotchy', 'braided', 'dotted', 'paisley')  # Fig. 4, train / val seen
HELDOUT_CLASSES = ('grid', 'honeycombed', 'marbled', 'woven', 'zigzagged')  # Fig. 4, val unseen
# Fixed class numbering for seeding: changing it changes every texture.
CLASS_NUMBER = {c: i for i, c in enumerate(TRAIN_CLASSES + HELDOUT_CLASSES)}
# Note: the paper gives no texture resolution; the presets set theirs (quick 128 px, paper 256 px).
TEXTURE_SIZE = 128


# ----------------------------------------------------------------------------- noise and colour
def value_noise(rng, gx, gy, period):
    """Smooth noise in [0, 1] at any grid coordinates (gx, gy): a (period, period) random grid, smoothed."""
    grid = rng.random((period, period))
    x0, y0 = np.floor(gx), np.floor(gy)
    fx, fy = _smooth01(gx - x0), _smooth01(gy - y0)
    x0, y0 = x0.astype(np.int64) % period, y0.astype(np.int64) % period
    x1, y1 = (x0 + 1) % period, (y0 + 1) % period
    top = grid[y0, x0] * (1 - fx) + grid[y0, x1] * fx
    bottom = grid[y1, x0] * (1 - fx) + grid[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def fractal_noise(rng, n, cells=4, octaves=4, persistence=0.5, turbulence=False):
    """(n, n) fractal noise in [0, 1], tiling: `octaves` layers of (c, c) random grids upsampled (separably),
    c = cells, 2 cells, ..., each `persistence` times as strong; turbulence sums |2 layer - 1| (marble)."""
    total, amp, norm = 0.0, 1.0, 0.0
    for o in range(octaves):
        c = int(cells) * 2 ** o
        t = (np.arange(n) + 0.5) / n * c  # pixel centres in grid units
        i0 = np.floor(t).astype(np.int64)
        f = _smooth01(t - i0)
        i0, i1 = i0 % c, (i0 + 1) % c
        grid = rng.random((c, c))
        rows = grid[i0] * (1 - f)[:, None] + grid[i1] * f[:, None]  # (n, c)
        layer = rows[:, i0] * (1 - f) + rows[:, i1] * f  # (n, n)
        total = total + amp * (np.abs(2 * layer - 1) if turbulence else layer)
        norm += amp
        amp *= persistence
    return total / norm


def rotated_fractal_noise(rng, x, y, cells=4, octaves=3, persistence=0.5):
    """fractal_noise at (x, y) with each octave turned by a random angle, which hides value noise's
    axis-aligned blockiness (for shapes, where it would show; does not tile)."""
    total, amp, norm = 0.0, 1.0, 0.0
    for o in range(octaves):
        c = int(cells) * 2 ** o
        u, v = _rotate(x, y, rng.uniform(0, 2 * np.pi))
        total = total + amp * value_noise(rng, u * c, v * c, 4 * c)
        norm += amp
        amp *= persistence
    return total / norm


def _smooth01(t):
    return t * t * (3 - 2 * t)


def _smoothstep(e0, e1, t):
    return _smooth01(np.clip((t - e0) / (e1 - e0), 0.0, 1.0))


def _standardise(a):
    return (a - a.mean()) / (a.std() + 1e-8)


def _rotate(x, y, angle):
    """Coordinates rotated by `angle` (radians) about the texture centre."""
    c, s = np.cos(angle), np.sin(angle)
    x, y = x - 0.5, y - 0.5
    return c * x + s * y + 0.5, -s * x + c * y + 0.5


def _mix(a, b, t):
    """Blend colour(s) a -> b by weight t (H, W); a, b are (3,) or (H, W, 3)."""
    t = t[..., None]
    return a * (1 - t) + b * t


def _tint(colour, field):
    """colour (3,) scaled by a brightness field (H, W) -> (H, W, 3)."""
    return colour * field[..., None]


LUMA = np.array([0.299, 0.587, 0.114])  # Rec. 601 luma weights of R, G, B


def _palette(rng, n):
    """n random colours (n, 3) in [0, 1]. Colours 0 and 1 differ strongly in luma (either may be the light
    one), so the pattern always reads; the rest are mid-tones."""
    hue = rng.random()
    offsets = rng.uniform(0.06, 0.5, n) * rng.choice([-1, 1], n)
    lumas = [rng.uniform(0.08, 0.32), rng.uniform(0.6, 0.9)] + list(rng.uniform(0.3, 0.75, n))
    sats = rng.uniform(0.25, 0.9, n)
    if rng.random() < 0.5:
        lumas[0], lumas[1] = lumas[1], lumas[0]
    colours = []
    for k in range(n):
        rgb = np.array(colorsys.hsv_to_rgb((hue + (k > 0) * offsets[k]) % 1, sats[k], 1.0))
        c = rgb * lumas[k] / max(LUMA @ rgb, 1e-3)      # luma lumas[k], blended towards white if it clips
        if c.max() > 1:
            c = c / c.max()
            c = c + (lumas[k] - LUMA @ c) / (1 - LUMA @ c + 1e-9) * (1 - c)
        colours.append(np.clip(c, 0, 1))
    return np.stack(colours)


def _cell_table(rng, n=64):
    """4 random values per lattice cell, repeating every n cells: lookup(i, j) -> (4, ...) for cell ids."""
    table = rng.random((4, n * n))

    def lookup(i, j):
        flat = (np.asarray(j, dtype=np.int64) % n) * n + np.asarray(i, dtype=np.int64) % n
        return table[:, flat]  # one flat gather, one contiguous array per value
    return lookup


# ----------------------------------------------------------------------------- one generator per class
# (rng, x, y, px) -> (H, W, 3) float RGB in [0, 1]; x (column) and y (row) are pixel centres in [0, 1), and
# px is one pixel in those units, to anti-alias every edge over ~1 px.
def _banded(rng, x, y, px):
    """Parallel stripes of varying widths, 2-3 colours, slightly wavy."""
    pal = _palette(rng, 3)
    u, v = _rotate(x, y, rng.uniform(0, np.pi))
    u = u + rng.uniform(0.0, 0.01) * (2 * value_noise(rng, 4 * v, 0 * v, 4) - 1)
    widths = rng.uniform(0.02, 0.12) * rng.uniform(0.4, 2.5, 256)  # >= 2.0 in total
    edges = np.concatenate([[-9.0], -0.3 + np.cumsum(widths)])  # u spans about [-0.22, 1.22]
    colour_of = np.cumsum(rng.integers(1, 3, 257)) % 3  # never two equal neighbours
    band_col = pal[colour_of] * rng.uniform(0.88, 1.1, (257, 1))  # (257, 3)
    band = np.clip(np.searchsorted(edges, u) - 1, 1, 255)  # edges[band] <= u < edges[band + 1]
    img = band_col[band]
    # anti-alias: blend towards the neighbouring band within half a pixel of an edge
    img = _mix(img, band_col[band + 1], np.clip(0.5 - (edges[band + 1] - u) / px, 0, 0.5))
    return _mix(img, band_col[band - 1], np.clip(0.5 - (u - edges[band]) / px, 0, 0.5))


def _blotchy(rng, x, y, px):
    """Irregular soft blobs: thresholded smooth noise on a mottled ground."""
    n = x.shape[0]
    pal = _palette(rng, 3)
    cells = rng.integers(5, 10)  # blob scale: about cells / 2 blobs across
    soft = rng.uniform(0.1, 0.4)  # edge softness, in standard deviations
    thr = rng.uniform(0.2, 1.0)  # blobs cover roughly 40% .. 15%
    second = rng.random() < 0.6  # a second, sparser blob colour
    mottle = fractal_noise(rng, n, cells=8, octaves=3)
    blob = _standardise(rotated_fractal_noise(rng, x, y, cells=cells, octaves=3, persistence=0.4))
    img = _tint(pal[0], 0.85 + 0.3 * mottle)
    img = _mix(img, _tint(pal[1], 0.9 + 0.2 * mottle), _smoothstep(thr - soft, thr + soft, blob))
    if second:
        blob2 = _standardise(rotated_fractal_noise(rng, x, y, cells=cells, octaves=3, persistence=0.4))
        thr2 = thr + rng.uniform(0.1, 0.5)
        img = _mix(img, pal[2], _smoothstep(thr2 - soft, thr2 + soft, blob2))
    return img


def _braided(rng, x, y, px):
    """Plaits: braids of slanted, shaded lobes that alternate left/right and tuck under the next one."""
    pal = _palette(rng, 4)
    pitch = 1.0 / rng.uniform(1.5, 3.5)  # braid-to-braid distance (normalised units)
    width = pitch * rng.uniform(0.75, 0.95)  # braid width
    row_h = width * rng.uniform(0.24, 0.32)  # lobe spacing along the braid
    tilt = rng.uniform(0.85, 1.1)  # lobe angle from the braid axis, radians
    fibre = min(rng.uniform(12, 20) / width, 40.0)  # fibre stripes along each lobe, per unit
    one_colour = rng.random() < 0.4
    u, v = _rotate(x, y, rng.uniform(0, np.pi) if rng.random() < 0.5 else rng.normal(0, 0.1))
    a = u / pitch
    col = np.floor(a)
    dx0 = (a - col - 0.5) * pitch  # across the braid, from its axis
    b = v / row_h + 0.5 * (col % 2)  # neighbouring braids half a lobe apart
    row = np.floor(b)
    img = _tint(pal[0], 0.5 + 0.4 * fractal_noise(rng, x.shape[0], cells=16, octaves=2))
    ca, sa = np.cos(tilt), np.sin(tilt)
    semi_along = 0.34 * width / sa  # lobe reaches from the braid edge past its axis
    semi_across = 1.05 * row_h * sa
    edge = 1.5 * px / semi_across  # anti-aliasing width in lobe radii
    in_braid = _smoothstep(width / 2, width / 2 - px, np.abs(dx0))
    # A lobe reaches < 1.4 rows from its centre: only this row's and its neighbours' cover a px; back to front
    for k in (-1, 0, 1):
        lobe = row + k
        side = np.where(lobe % 2 == 0, 1.0, -1.0)
        dx = dx0 - side * 0.14 * width
        dy = (b - lobe - 0.5) * row_h
        along = (-side * sa * dx + ca * dy) / semi_along
        across = (side * ca * dx + sa * dy) / semi_across
        r2 = along ** 2 + across ** 2
        tuck = 1 - 0.55 * np.clip(along, 0, 1) ** 2  # darker where it dives under
        stripes = 0.85 + 0.15 * np.sin(fibre * 2 * np.pi * across * semi_across)
        shade = np.sqrt(np.clip(1 - r2, 0, 1)) ** 0.6 * tuck * stripes
        colour = pal[1] if one_colour else pal[1:][(lobe % 3).astype(int)]
        alpha = _smoothstep(1.0, 1.0 - edge, np.sqrt(r2)) * in_braid
        img = _mix(img, colour * (0.2 + 0.9 * shade)[..., None], alpha)
    return img


def _dotted(rng, x, y, px):
    """Dots on a square or hexagonal lattice, regular or jittered, 1-2 colours."""
    pal = _palette(rng, 3)
    cell_random = _cell_table(rng)
    spacing = 1.0 / rng.uniform(4, 13)
    hexagonal = rng.random() < 0.5
    radius = rng.uniform(0.15, 0.36)  # in cells
    size_var = rng.uniform(0.0, 0.4)
    max_jitter = 0.48 - radius * (1 + size_var / 2)  # dots stay inside their cell
    jitter = 0.0 if rng.random() < 0.5 else rng.uniform(0.0, max_jitter)
    two_colours = rng.random() < 0.4
    u, v = _rotate(x, y, rng.uniform(0, np.pi / 2))
    b = v / spacing
    j = np.floor(b)
    a = u / spacing + (0.5 * (j % 2) if hexagonal else 0.0)
    i = np.floor(a)
    t = cell_random(i, j)  # (4, H, W)
    cx = 0.5 + jitter * (2 * t[0] - 1)
    cy = 0.5 + jitter * (2 * t[1] - 1)
    r = radius * (1 + size_var * (t[2] - 0.5))
    dist = np.hypot(a - i - cx, b - j - cy)
    edge = 0.7 * px / spacing  # in cells
    dot = _smoothstep(r + edge, r - edge, dist)
    ground = _tint(pal[0], 0.9 + 0.2 * fractal_noise(rng, x.shape[0], cells=4, octaves=3))
    ink = np.where(((t[3] < 0.5) & two_colours)[..., None], pal[2], pal[1])
    return _mix(ground, ink, dot)


def _paisley(rng, x, y, px):
    """Paisley motifs: a round head with a curved tapering tail, an outline, an inner ring, a centre dot."""
    pal = _palette(rng, 4)
    cell_random = _cell_table(rng)
    cells = rng.uniform(2.5, 4.5)  # motifs across
    head = rng.uniform(0.18, 0.24)  # head radius, in cells
    tail = rng.uniform(1.2, 1.8)  # tail length, in head radii
    sharp = rng.choice([4, 6, 8])  # tail taper: larger is thinner
    swirl = rng.uniform(2.0, 4.0) * rng.choice([-1, 1])  # tail curl, radians per cell
    u, v = _rotate(x, y, rng.uniform(0, 2 * np.pi))
    a, b = u * cells, v * cells
    i0, j0 = np.floor(a), np.floor(b)
    # A motif reaches < 0.85 cells from its jittered centre: the 2 x 2 cells nearest a px hold all of them.
    di = np.where(a - i0 < 0.5, -1, 1)
    dj = np.where(b - j0 < 0.5, -1, 1)
    ci = i0[None] + np.stack([0 * di, di, 0 * di, di])  # (4, H, W)
    cj = j0[None] + np.stack([0 * dj, 0 * dj, dj, dj])
    t = cell_random(ci, cj)  # (4 values, 4 cells, H, W)
    px_, py_ = a - (ci + 0.5 + 0.25 * (t[0] - 0.5)), b - (cj + 0.5 + 0.25 * (t[1] - 0.5))
    scale = head * (0.85 + 0.3 * t[3])
    r = np.hypot(px_, py_) + 1e-9
    phi = 2 * np.pi * t[2] + swirl * np.maximum(r - scale, 0)  # bend the tail
    cos_theta = (np.cos(phi) * px_ + np.sin(phi) * py_) / r
    h2 = ((1 + cos_theta) / 2) ** 2  # 1 along the tail direction, 0 opposite
    h4 = h2 * h2
    taper = {4: h4, 6: h4 * h2, 8: h4 * h4}[sharp]  # = h ** sharp, without a slow float power
    rho = r / (scale * (1 + tail * taper))  # 1 on the outline
    nearest = np.argmin(rho, axis=0)[None]  # (1, H, W)
    best = np.take_along_axis(rho, nearest, 0)[0]  # (H, W)
    alt = np.take_along_axis(t[3], nearest, 0)[0] < 0.5  # per-motif colour swap
    fill = np.where(alt[..., None], pal[2], pal[1])
    ring = np.where(alt[..., None], pal[1], pal[3])
    e = px * cells / head  # one pixel in rho units at the head
    img = _tint(pal[0], 0.9 + 0.2 * fractal_noise(rng, x.shape[0], cells=6, octaves=3))
    img = _mix(img, pal[0] * 0.5, _smoothstep(1.0 + e, 1.0, best))  # outline
    img = _mix(img, fill, _smoothstep(0.9, 0.9 - e, best))
    img = _mix(img, ring, _smoothstep(0.7, 0.7 - e, best) * _smoothstep(0.5 - e, 0.5, best))
    return _mix(img, ring * 0.6 + pal[0] * 0.4, _smoothstep(0.25, 0.25 - e, best))


def _grid(rng, x, y, px):
    """Thin lines crossing at right angles; sometimes graph paper (every k-th bold), or rectangles."""
    pal = _palette(rng, 3)
    n_lines = rng.uniform(4, 12)
    ratio = 1.0 if rng.random() < 0.6 else rng.uniform(0.5, 2.0)
    width = rng.uniform(0.03, 0.1)  # line half-width, in cells
    major = rng.choice([1, 1, 4, 5])  # every major-th line is bold
    u, v = _rotate(x, y, rng.uniform(0, np.pi / 2) if rng.random() < 0.5 else rng.normal(0, 0.05))
    img = _tint(pal[0], 0.9 + 0.2 * fractal_noise(rng, x.shape[0], cells=5, octaves=3))
    for g, per_unit in ((u * n_lines, n_lines), (v * n_lines * ratio, n_lines * ratio)):
        nearest = np.round(g)  # lines at integer grid coordinates
        bold = (nearest % major == 0) & (major > 1)
        w = np.where(bold, 2 * width, width)
        edge = 0.7 * px * per_unit
        line = _smoothstep(w + edge, w - edge, np.abs(g - nearest))
        img = _mix(img, np.where(bold[..., None], pal[2], pal[1]), line)
    return img


def _honeycombed(rng, x, y, px):
    """Hexagonal cells with walls; each cell shaded darker towards its walls."""
    pal = _palette(rng, 3)
    cell_random = _cell_table(rng)
    cells = rng.uniform(3, 9)  # hexagons across
    wall = rng.uniform(0.03, 0.12)  # wall half-width; centre-to-edge distance is 0.5
    depth = rng.uniform(0.1, 0.6)
    u, v = _rotate(x, y, rng.uniform(0, np.pi / 3))
    # hexagon centres: two rectangular lattices of period (1, sqrt 3), offset by half
    p = np.stack([u * cells, v * cells])  # (2, H, W)
    period = np.array([1.0, np.sqrt(3)])[:, None, None]
    q = np.stack([p, p - period / 2])  # (2 lattices, 2, H, W)
    ij = np.floor(q / period)
    rel = q - (ij + 0.5) * period
    k = np.argmin((rel ** 2).sum(1), axis=0)[None, None]  # (1, 1, H, W), nearer lattice
    rel = np.take_along_axis(rel, k, 0)[0]  # (2, H, W)
    ij = np.take_along_axis(ij, k, 0)[0].astype(np.int64) * 2 + k[0]  # unique cell ids
    lx, ly = np.abs(rel[0]), np.abs(rel[1])
    hex_d = np.maximum(lx, 0.5 * lx + np.sqrt(3) / 2 * ly)  # 0.5 on the edge
    t = cell_random(ij[0], ij[1])  # (4, H, W)
    shade = (1 - depth * (hex_d / 0.5) ** 2) * (0.85 + 0.3 * t[0])
    cell = np.where((t[1] < 0.2)[..., None], pal[2], pal[1]) * shade[..., None]
    edge = 0.7 * px * cells
    return _mix(cell, pal[0], _smoothstep(0.5 - wall - edge, 0.5 - wall + edge, hex_d))


def _marbled(rng, x, y, px):
    """Marble: the sine of a coordinate warped by turbulence gives veins (crisp cores in soft halos), plus a
    fainter crossing family, over a cloudy ground."""
    n = x.shape[0]
    pal = _palette(rng, 3)
    angle = rng.uniform(0, np.pi)
    turb = fractal_noise(rng, n, cells=2, octaves=4, persistence=0.5, turbulence=True)
    flow = fractal_noise(rng, n, cells=2, octaves=3, persistence=0.5)
    cloud = fractal_noise(rng, n, cells=3, octaves=4)
    thickness = fractal_noise(rng, n, cells=3, octaves=2)
    img = _mix(pal[1], pal[2], 0.6 * _smoothstep(0.25, 0.75, cloud))
    for family, strength in ((0, 1.0), (1, 0.5)):  # main veins, then crossing ones
        u, _ = _rotate(x, y, angle + family * rng.uniform(0.6, 1.2))
        freq = rng.uniform(1.0, 2.5)  # veins per unit
        warp = rng.uniform(0.6, 1.6)
        ridge = 1 - np.abs(np.sin(2 * np.pi * (freq * u + warp * (turb + flow) + family * cloud)))
        core = ridge ** (rng.uniform(6, 12) * (0.5 + 1.5 * thickness))
        halo = ridge ** 3 * thickness
        img = _mix(img, pal[0], strength * np.clip(core + 0.4 * halo, 0, 1))
    return img


def _woven(rng, x, y, px):
    """Basket weave: strands in groups of 1-3 passing over and under, shaded like cylinders that darken
    where they dive; the strand below shows, darker, in the gaps."""
    pal = _palette(rng, 3)
    n_strands = rng.choice([1, 1, 2, 3])
    cells = rng.uniform(3, 8) / np.sqrt(n_strands)  # over/under cells across
    gap = rng.uniform(0.12, 0.3)  # between strands, fraction of strand pitch
    same = rng.random() < 0.4
    light = pal[np.argmax(pal[:2].sum(1))]  # strands light, the holes dark
    warp_col, weft_col = light, light * 0.8 if same else pal[2]
    u, v = _rotate(x, y, rng.uniform(0, np.pi / 2) if rng.random() < 0.4 else rng.normal(0, 0.04))
    a, b = u * cells, v * cells
    h_on_top = (np.floor(a) + np.floor(b)) % 2 == 0  # horizontal strand over the vertical one
    fib_h = value_noise(rng, a * 3, b * 30 * n_strands, 64)  # fibres along each direction
    fib_v = value_noise(rng, a * 30 * n_strands, b * 3, 64)

    def strand(along, across, fib):  # -> (profile: 0 centre, 1 edge; shade)
        prof = np.abs(2 * ((across % 1) * n_strands % 1) - 1) / (1 - gap)
        cyl = np.sqrt(np.clip(1 - prof ** 2, 0, 1))
        dive = 1 - 0.5 * np.abs(2 * (along % 1) - 1) ** 3
        return prof, cyl * dive * (0.85 + 0.3 * fib)

    prof_h, shade_h = strand(a, b, fib_h)  # horizontal strands run along a
    prof_v, shade_v = strand(b, a, fib_v)
    top_prof = np.where(h_on_top, prof_h, prof_v)
    top = np.where(h_on_top[..., None], _tint(warp_col, 0.2 + 0.85 * shade_h),
                   _tint(weft_col, 0.2 + 0.85 * shade_v))
    under_prof = np.where(h_on_top, prof_v, prof_h)
    under = np.where(h_on_top[..., None], _tint(weft_col, 0.1 + 0.45 * shade_v),
                     _tint(warp_col, 0.1 + 0.45 * shade_h))
    edge = px * cells * n_strands / (1 - gap)  # one pixel in profile units
    img = _mix(pal[0] * 0.3, under, _smoothstep(1 + edge, 1 - edge, under_prof))
    return _mix(img, top, _smoothstep(1 + edge, 1 - edge, top_prof))


def _zigzagged(rng, x, y, px):
    """Zigzags: stripes displaced by a triangle wave, thin lines on a ground or bands of 2-3 colours."""
    pal = _palette(rng, 3)
    u, v = _rotate(x, y, rng.uniform(0, np.pi))
    period = 1.0 / rng.uniform(2.5, 7)  # zigzag wavelength, along u
    amp = period * rng.uniform(0.3, 0.9)
    spacing = rng.uniform(0.05, 0.18)  # between zigzags, along v
    w = (v + amp * 2 * np.abs((u / period) % 1 - 0.5)) / spacing  # zigzag number, continuous
    k = np.floor(w)
    f = w - k
    edge = px * np.hypot(1, 2 * amp / period) / spacing  # one pixel in w units
    if rng.random() < 0.5:  # thin zigzag lines on a ground
        duty = rng.uniform(0.15, 0.4)
        line = _smoothstep(-edge / 2, edge / 2, f) * _smoothstep(duty + edge / 2, duty - edge / 2, f)
        line = np.maximum(line, _smoothstep(1 - edge / 2, 1 + edge / 2, f))  # next line's edge
        ground = _tint(pal[0], 0.9 + 0.2 * fractal_noise(rng, x.shape[0], cells=4, octaves=3))
        ink = np.where(((k % 2 == 0) | (rng.random() < 0.5))[..., None], pal[1], pal[2])
        return _mix(ground, ink, line)
    n = rng.integers(2, 4)
    img = pal[(k % n).astype(int)]
    return _mix(img, pal[((k - 1) % n).astype(int)], _smoothstep(edge / 2, -edge / 2, f))


GENERATORS = {'banded': _banded, 'blotchy': _blotchy, 'braided': _braided, 'dotted': _dotted,
              'paisley': _paisley, 'grid': _grid, 'honeycombed': _honeycombed, 'marbled': _marbled,
              'woven': _woven, 'zigzagged': _zigzagged}


def _check_class(cls):
    if cls not in GENERATORS:
        raise InputError(f'unknown texture class {cls!r}; procedural classes are: {", ".join(GENERATORS)}')


def make_texture(cls: str, index: int, size: int = TEXTURE_SIZE) -> np.ndarray:
    """Procedural texture number `index` of class `cls`, (size, size, 3) uint8, seeded by (class, index)
    only: the pattern's parameters do not depend on `size`."""
    _check_class(cls)
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
        raise ValueError(f'texture index must be a non-negative int, got {index!r}')
    rng = np.random.default_rng([CLASS_NUMBER[cls], int(index)])
    coords = (np.arange(size) + 0.5) / size
    x, y = np.meshgrid(coords, coords)  # (size, size) each; x is the column
    img = GENERATORS[cls](rng, x, y, 1.0 / size)  # (size, size, 3) float
    img = img * (0.92 + 0.16 * fractal_noise(rng, size, cells=2, octaves=2))[..., None]  # uneven light
    img = img + rng.normal(0.0, 0.012, img.shape)  # grain; drawn last (its draws depend on size)
    return np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)
