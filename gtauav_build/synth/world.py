"""The second-generation synthetic world: relief, a river, irregular land cover, buildings and trees in 3D.

Every value is a pure function of the ground position (u metres east, v metres south of the world's north-west
corner) and the seed, so the texture, the DSM (terrain, roofs, tree crowns) and the DEM (terrain alone) are
generated window by window at any size and resolution, and agree with one another. Nothing lies on a lattice:

- relief: synth/relief.py's hills, with a valley carved along a river;
- the river: the zero contour of a smooth, domain-warped noise field (so it meanders), 10-22 m wide;
- roads: two families of contour lines of a tilted plane bent by noise (they curve and cross at any angle,
  and never close into loops), 7 m wide;
- fields: a warped, stretched Voronoi tessellation (irregular polygons), each parcel with its crop and row
  heading, hedged at its borders; forest and town where two coarse noise fields say so;
- town: Voronoi blocks bounded by streets; buildings on lots along each block's own heading, each its own
  size, storeys, flat or gabled roof and colour;
- trees: crowns on jittered sites (dense in forest, scattered elsewhere), each its own radius, height, shade;
- seasons (SEASONS): the same world's land cover as another season draws it (the satellite side of a cross-season
  benchmark): summer as above; autumn with harvested or ploughed parcels and turning leaves; winter leaf-off
  (branches over the ground under them), ploughed or sown parcels and dull grass; snow: winter under snow on open
  ground and roofs; spring with young crops, rapeseed in flower and the river in flood. Only colours change: the DSM
  and DEM are the summer's in every season.

The smooth fields (river and road distances, where town and forest are) are evaluated on a global 4 m lattice
and interpolated bilinearly: still a pure function of position, at a sixtieth of the cost. The generator is
compiled (numba) and releases the GIL.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .relief import _waves

FIELD_STEP = 4.0  # metres between the lattice nodes of the smooth fields
RIVER_DEPTH, VALLEY = 6.0, 120.0  # the valley floor lies this far below the hills at the river, this wide
ROAD_WIDTH, ROAD_SPACING = 7.0, 320.0
STREET_WIDTH = 9.0
TOWN = 0.6  # the urban field's level above which there is town
FOREST = 0.36  # the wild field's level below which there is forest (where there is no town)
LOT, TREE_SITE = 17.0, 7.0  # metres: building lots along a block's heading; tree sites
PARCEL, BLOCK = 95.0, 72.0  # the fields' and town blocks' Voronoi spacing
# land-cover colours (RGB); crops, flat roofs, gabled roofs
GRASS, ROAD, STREET, WATER = (96.0, 118.0, 70.0), (88.0, 88.0, 92.0), (118.0, 116.0, 112.0), (40.0, 64.0, 80.0)
SHORE, FLOOR, YARD, LEAF = (165.0, 155.0, 125.0), (52.0, 66.0, 40.0), (104.0, 122.0, 82.0), (58.0, 84.0, 44.0)
CROPS = np.array([(122, 142, 62), (172, 160, 92), (96, 122, 56), (142, 112, 72), (186, 176, 122), (80, 106, 52),
                  (150, 150, 80)], np.float64)
FLAT_ROOFS = np.array([(120, 120, 124), (176, 172, 166), (84, 84, 90), (150, 146, 136)], np.float64)
GABLE_ROOFS = np.array([(152, 72, 58), (128, 84, 64), (100, 96, 100), (170, 110, 80)], np.float64)

SEASONS = {"summer": 0, "autumn": 1, "winter": 2, "snow": 3, "spring": 4}
STUBBLE, PLOUGHED, LITTER, BARK = (186.0, 166.0, 116.0), (112.0, 86.0, 62.0), (96.0, 74.0, 48.0), (104.0, 94.0, 86.0)
AUTUMN_LEAVES = np.array([(176, 112, 48), (150, 122, 58), (128, 70, 40), (70, 92, 46)], np.float64)
SPRING_CROPS = np.array([(118, 158, 64), (212, 200, 62), (126, 104, 76), (100, 140, 58)], np.float64)
SNOW = (232.0, 234.0, 240.0)
FLOOD = 1.3  # the river's width in spring, times its summer width

_jit = numba.njit(cache=True, nogil=True)


@_jit
def _mix(ix, iy, seed, salt):
    """A 64-bit hash of integer lattice coordinates (splitmix-style)."""
    h = (np.uint64(np.int64(ix)) * np.uint64(0x9E3779B97F4A7C15)) ^ (np.uint64(np.int64(iy))
                                                                     * np.uint64(0xC2B2AE3D27D4EB4F))
    h ^= np.uint64(np.int64(seed * 0x165667B1 + salt * 0x27D4EB2F))
    h ^= h >> np.uint64(31)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(29)
    h *= np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(32)
    return h


@_jit
def _bits(h, k):
    """The k-th of eight 8-bit fields of a hash, as [0, 1)."""
    return float((h >> np.uint64(8 * k)) & np.uint64(255)) / 256.0


@_jit
def _unit(h):
    return float(h >> np.uint64(11)) / 9007199254740992.0


@_jit
def _noise(u, v, scale, seed, salt, octaves):
    """Smooth value noise in [0, 1], features about ``scale`` metres, ``octaves`` at halved scales."""
    total, amp, norm = 0.0, 1.0, 0.0
    for k in range(octaves):
        fu, fv = u / (scale / 2.0**k), v / (scale / 2.0**k)
        iu, iv = math.floor(fu), math.floor(fv)
        tu, tv = fu - iu, fv - iv
        tu, tv = tu * tu * (3 - 2 * tu), tv * tv * (3 - 2 * tv)
        i, j, s = np.int64(iu), np.int64(iv), salt + 17 * k
        a = _unit(_mix(i, j, seed, s)) * (1 - tu) + _unit(_mix(i + 1, j, seed, s)) * tu
        b = _unit(_mix(i, j + 1, seed, s)) * (1 - tu) + _unit(_mix(i + 1, j + 1, seed, s)) * tu
        total += amp * (a * (1 - tv) + b * tv)
        norm += amp
        amp *= 0.5
    return total / norm


@_jit
def _river(u, v, seed):
    """The river's field: its zero contour is the river's centre line."""
    wu = u + 600.0 * (_noise(u, v, 900.0, seed, 301, 1) - 0.5)
    wv = v + 600.0 * (_noise(u, v, 900.0, seed, 302, 1) - 0.5)
    return _noise(wu, wv, 1400.0, seed, 303, 2) - 0.5


@_jit
def _road(u, v, seed, angle, salt):
    """A road family's field: a tilted plane (a unit per ROAD_SPACING metres) bent by noise; roads are its
    integer contours."""
    plane = (u * math.cos(angle) + v * math.sin(angle)) / ROAD_SPACING
    return plane + 1.3 * (_noise(u, v, 1200.0, seed, salt, 2) - 0.5)


@_jit
def _to_contour(f0, fu0, fu1, fv0, fv1, e, period_one):
    """Metres to the nearest contour (of the field's integers when ``period_one``, else its zero) from the field
    and its values e metres either way along u and v."""
    g = math.hypot(fu1 - fu0, fv1 - fv0) / (2 * e)
    d = abs(f0 - round(f0)) if period_one else abs(f0)
    return d / max(g, 1e-12)


@_jit
def _smooth_fields(u, v, seed, angles):
    """(river distance, river width, road distance, urban, wild) at one point, all smooth in position."""
    e = 1.0
    river = _to_contour(_river(u, v, seed), _river(u - e, v, seed), _river(u + e, v, seed), _river(u, v - e, seed),
                        _river(u, v + e, seed), e, False)
    road = 1e9
    for k in range(2):
        a, s = angles[k], 401 + k
        if _noise(u, v, 1500.0, seed, 411 + k, 1) < 0.3:
            continue  # this family has no road here: the network has gaps, ends and lone stretches
        road = min(road, _to_contour(_road(u, v, seed, a, s), _road(u - e, v, seed, a, s), _road(u + e, v, seed, a, s),
                                     _road(u, v - e, seed, a, s), _road(u, v + e, seed, a, s), e, True))
    return (river, 10.0 + 12.0 * _noise(u, v, 900.0, seed, 304, 1), road, _noise(u, v, 450.0, seed, 501, 3),
            _noise(u, v, 400.0, seed, 502, 3))


@_jit
def _field_lattice(i0, j0, ni, nj, seed, angles):
    """The smooth fields at lattice nodes (i0 + i, j0 + j) * FIELD_STEP, i along u: (nj, ni, 5)."""
    out = np.empty((nj, ni, 5))
    for j in range(nj):
        for i in range(ni):
            f = _smooth_fields((i0 + i) * FIELD_STEP, (j0 + j) * FIELD_STEP, seed, angles)
            for k in range(5):
                out[j, i, k] = f[k]
    return out


@_jit
def _lerp_field(lat, i0, j0, u, v, k):
    """Field k at (u, v), bilinear between the lattice nodes around it (global nodes: any window agrees)."""
    fu, fv = u / FIELD_STEP, v / FIELD_STEP
    iu, iv = math.floor(fu), math.floor(fv)
    tu, tv = fu - iu, fv - iv
    i, j = int(iu) - i0, int(iv) - j0
    a = lat[j, i, k] * (1 - tu) + lat[j, i + 1, k] * tu
    b = lat[j + 1, i, k] * (1 - tu) + lat[j + 1, i + 1, k] * tu
    return a * (1 - tv) + b * tv


@_jit
def _voronoi(u, v, spacing, seed, salt):
    """The jittered-lattice Voronoi cell of a point: (its hash, its seed point u, v, the gap between the nearest
    and second-nearest seed distances: 0 on a border)."""
    iu, iv = math.floor(u / spacing), math.floor(v / spacing)
    best, second, cell, su, sv = 1e18, 1e18, np.uint64(0), 0.0, 0.0
    for du in range(-1, 2):
        for dv in range(-1, 2):
            cu, cv = np.int64(iu + du), np.int64(iv + dv)
            h = _mix(cu, cv, seed, salt)
            pu, pv = (cu + 0.1 + 0.8 * _bits(h, 0)) * spacing, (cv + 0.1 + 0.8 * _bits(h, 1)) * spacing
            d = math.hypot(u - pu, v - pv)
            if d < best:
                second, best, cell, su, sv = best, d, h, pu, pv
            elif d < second:
                second = d
    return cell, su, sv, second - best


@_jit
def _building(u, v, seed, block, bu, bv, urban, lat, i0, j0):
    """The building on the lot a town point falls in, if any: (height above the ground, 0 for none; roof RGB).
    Lots lie on a lattice along the block's own heading; one building at most per lot, inside it, and only where
    its four corners lie in the block, 2 m or more from its streets and from roads."""
    theta = 2 * math.pi * _bits(block, 2)
    a = math.cos(theta) * (u - bu) + math.sin(theta) * (v - bv)
    b = -math.sin(theta) * (u - bu) + math.cos(theta) * (v - bv)
    ia, ib = math.floor(a / LOT), math.floor(b / LOT)
    h = _mix(np.int64(ia) + np.int64(block >> np.uint64(40)), np.int64(ib), seed, 600)
    if _bits(h, 0) > 0.88:
        return 0.0, 0.0, 0.0, 0.0
    length, width = (0.5 + 0.35 * _bits(h, 1)) * LOT, (0.45 + 0.35 * _bits(h, 2)) * LOT
    ca = (ia + 0.5) * LOT + (_bits(h, 3) - 0.5) * (LOT - length)
    cb = (ib + 0.5) * LOT + (_bits(h, 4) - 0.5) * (LOT - width)
    da, db = abs(a - ca), abs(b - cb)
    if da >= length / 2 or db >= width / 2:
        return 0.0, 0.0, 0.0, 0.0
    for sa, sb in ((-1, -1), (-1, 1), (1, 1), (1, -1)):  # the whole footprint in this block, clear of streets
        qa, qb = ca + sa * length / 2, cb + sb * width / 2
        qu = bu + math.cos(theta) * qa - math.sin(theta) * qb
        qv = bv + math.sin(theta) * qa + math.cos(theta) * qb
        corner, _, _, gap = _voronoi(qu, qv, BLOCK, seed, 520)
        if corner != block or gap < STREET_WIDTH + 2.0 or _lerp_field(lat, i0, j0, qu, qv, 2) < ROAD_WIDTH / 2 + 2:
            return 0.0, 0.0, 0.0, 0.0
    storeys = 1 + math.floor(_bits(h, 5) * (2 + 5 * min(max((urban - TOWN) / 0.2, 0.0), 1.0)))
    if _bits(h, 6) < 0.55:  # gabled: the ridge along the long axis, a 17-degree pitch; the two slopes differ
        c = GABLE_ROOFS[int(_bits(h, 7) * len(GABLE_ROOFS))] * (1.08 if b > cb else 0.9)
        return 3.0 * storeys + 1.0 + 0.3 * (width / 2 - db), c[0], c[1], c[2]
    c = FLAT_ROOFS[int(_bits(h, 7) * len(FLAT_ROOFS))] * (0.95 + 0.1 * da / length)
    return 3.0 * storeys + 1.0, c[0], c[1], c[2]


@_jit
def _tree(u, v, seed, density, forest):
    """The tallest crown over a point: (height above the ground, 0 for none; its shade factor; its tree's hash)."""
    iu, iv = math.floor(u / TREE_SITE), math.floor(v / TREE_SITE)
    top, shade, tree = 0.0, 1.0, np.uint64(0)
    for du in range(-1, 2):
        for dv in range(-1, 2):
            cu, cv = np.int64(iu + du), np.int64(iv + dv)
            h = _mix(cu, cv, seed, 700)
            if _bits(h, 4) >= density:
                continue
            radius = 2.0 + 2.5 * _bits(h, 2)
            r = math.hypot(u - (cu + _bits(h, 0)) * TREE_SITE, v - (cv + _bits(h, 1)) * TREE_SITE) / radius
            if r >= 1:
                continue
            tall = (9.0 + 11.0 * _bits(h, 3)) if forest else (6.0 + 8.0 * _bits(h, 3))
            crown = tall - 0.55 * tall * (1.0 - math.sqrt(1.0 - r * r))  # a half-ellipsoid over 45% of the tree
            if crown > top:
                top, shade, tree = crown, (0.8 + 0.35 * _bits(h, 2)) * (1.08 - 0.3 * r * r), h
    return top, shade, tree


@_jit
def _ground(u, v, relief_m, waves, river, width):
    """The DEM: synth/relief.py's hills with the river's valley carved in and its bed below that."""
    s = 0.0
    for k in range(waves.shape[1]):
        lam, th, ph, w = waves[0, k], waves[1, k], waves[2, k], waves[3, k]
        s += w * math.sin(2 * math.pi * (u * math.cos(th) + v * math.sin(th)) / lam + ph)
    bed = min(max(1.0 - river / (0.5 * width + 3.0), 0.0), 1.0)
    return relief_m * (s + 1.0) / 2.0 - RIVER_DEPTH * math.exp(-(river / VALLEY) ** 2) - 1.5 * bed


@_jit
def _fields_colour(u, v, seed, angle, season):
    """A point's field parcel: its crop in rows along the parcel's heading (as ``season`` finds it), or a hedge;
    (r, g, b, on a hedge)."""
    a = (u * math.cos(angle) + v * math.sin(angle)) / 1.7  # parcels stretched along the first roads' heading
    b = -u * math.sin(angle) + v * math.cos(angle)
    a += 30.0 * (_noise(u, v, 300.0, seed, 503, 1) - 0.5)
    b += 30.0 * (_noise(u, v, 300.0, seed, 504, 1) - 0.5)
    cell, _, _, gap = _voronoi(a, b, PARCEL, seed, 510)
    if gap < 2.5:
        return FLOOR[0], FLOOR[1], FLOOR[2], True
    if _bits(cell, 3) < 0.15:
        return GRASS[0], GRASS[1], GRASS[2], False
    c = CROPS[int(_bits(cell, 4) * len(CROPS))]
    pick = _bits(cell, 6)
    if season == 1:  # harvested: stubble, or ploughed soil
        c = np.array(STUBBLE) if pick < 0.55 else np.array(PLOUGHED)
    elif season >= 2 and season <= 3:  # ploughed, or winter wheat sown in rows
        c = np.array(PLOUGHED) * (0.9 + 0.2 * _bits(cell, 7)) if pick < 0.6 else np.array((92.0, 112.0, 70.0))
    elif season == 4:
        c = SPRING_CROPS[int(pick * len(SPRING_CROPS))]
    heading = math.pi * _bits(cell, 5)
    k = 0.92 + 0.07 * math.sin(2 * math.pi * (u * math.cos(heading) + v * math.sin(heading)) / 3.0)
    return c[0] * k, c[1] * k, c[2] * k, False


@_jit
def _leaves(u, v, seed, season, shade, tree, r, g, b):
    """A crown's colour as ``season`` finds it (``tree`` its hash), over ground coloured (r, g, b)."""
    leaf = 0.9 + 0.2 * _noise(u, v, 60.0, seed, 902, 1)
    if season == 1:  # each tree turns its own colour
        c = AUTUMN_LEAVES[int(_bits(tree, 6) * len(AUTUMN_LEAVES))]
        return c[0] * leaf * shade, c[1] * leaf * shade, c[2] * leaf * shade
    if season == 2 or season == 3:  # leaf-off: branches over what lies below
        k = 0.45 * shade
        return k * BARK[0] + (1 - k) * r, k * BARK[1] + (1 - k) * g, k * BARK[2] + (1 - k) * b
    lg = 1.18 if season == 4 else 1.0
    return LEAF[0] * leaf * shade, LEAF[1] * leaf * shade * lg, LEAF[2] * leaf * shade


@_jit
def _point(u, v, seed, relief_m, waves, lat, i0, j0, angles, season):
    """Everything of one ground point: (r, g, b of the view from above in ``season``, DSM height, DEM height)."""
    river, width = _lerp_field(lat, i0, j0, u, v, 0), _lerp_field(lat, i0, j0, u, v, 1)
    road, urban, wild = _lerp_field(lat, i0, j0, u, v, 2), _lerp_field(lat, i0, j0, u, v, 3), \
        _lerp_field(lat, i0, j0, u, v, 4)
    dem = _ground(u, v, relief_m, waves, river, width)
    detail = _noise(u, v, 30.0, seed, 901, 3)
    if river < width / 2:  # water: flat, no objects
        k = 0.92 + 0.16 * detail
        return WATER[0] * k, WATER[1] * k, WATER[2] * k, dem, dem
    flooded = season == 4 and river < FLOOD * width / 2  # the spring's flood: water over the banks, the DSM kept
    town, density, hedge, paved = urban > TOWN, 0.03, False, False
    forest = wild < FOREST and not town
    height, r, g, b = 0.0, GRASS[0], GRASS[1], GRASS[2]
    if road < ROAD_WIDTH / 2:
        r, g, b, density, paved = ROAD[0], ROAD[1], ROAD[2], 0.0, True
    elif river < width / 2 + 4.0:
        r, g, b = SHORE
    elif town:
        block, bu, bv, gap = _voronoi(u, v, BLOCK, seed, 520)
        k = 0.85 + 0.3 * detail
        r, g, b, density = YARD[0] * k, YARD[1] * k, YARD[2] * k, 0.12
        if gap < STREET_WIDTH:
            r, g, b, density, paved = STREET[0], STREET[1], STREET[2], 0.0, True
        else:
            height, br, bg, bb = _building(u, v, seed, block, bu, bv, urban, lat, i0, j0)
            if height > 0:
                r, g, b = br, bg, bb
    elif forest:
        r, g, b, density = FLOOR[0], FLOOR[1], FLOOR[2], 0.9
        if season >= 1 and season <= 3:
            r, g, b = LITTER
    else:
        r, g, b, hedge = _fields_colour(u, v, seed, angles[0], season)
        density = 0.45 if hedge else 0.03
    if season >= 1 and season <= 3 and r == GRASS[0] and g == GRASS[1]:  # grass past its season
        r, g, b = 124.0, 122.0, 88.0
    if season == 3 and not paved:  # snow on open ground and roofs (roads and streets cleared)
        k = 0.94 + 0.06 * detail
        r, g, b = SNOW[0] * k, SNOW[1] * k, SNOW[2] * k
    crown, shade, tree = _tree(u, v, seed, density, forest)
    if crown > height:
        r, g, b = _leaves(u, v, seed, season, shade, tree, r, g, b)
        height = crown
    if flooded and height == 0.0:
        k = 0.92 + 0.16 * detail
        return WATER[0] * k, WATER[1] * k, WATER[2] * k, dem, dem
    grain = 0.95 + 0.1 * _bits(_mix(np.int64(math.floor(u * 4)), np.int64(math.floor(v * 4)), seed, 903), 0)
    k = (0.88 + 0.24 * detail) * grain
    return r * k, g * k, b * k, dem + height, dem


@_jit
def _window(us, vs, seed, relief_m, waves, lat, i0, j0, angles, colour, rgb, dsm, dem, season):
    for j in range(len(vs)):
        for i in range(len(us)):
            r, g, b, top, ground = _point(us[i], vs[j], seed, relief_m, waves, lat, i0, j0, angles, season)
            if colour:
                rgb[j, i, 0] = min(max(r + 0.5, 0.0), 255.0)
                rgb[j, i, 1] = min(max(g + 0.5, 0.0), 255.0)
                rgb[j, i, 2] = min(max(b + 0.5, 0.0), 255.0)
            dsm[j, i], dem[j, i] = top, ground


def road_angles(seed: int) -> np.ndarray:
    """The two road families' headings, radians (60-120 degrees apart)."""
    rng = np.random.default_rng([seed, 0x20AD])
    a = rng.uniform(0.0, np.pi)
    return np.array([a, a + rng.uniform(np.pi / 3, 2 * np.pi / 3)])


def world_window(col0: int, row0: int, width: int, height: int, step: float, seed: int = 0,
                 relief_m: float = 60.0, colour: bool = True, season: str = "summer"):
    """A window of the world sampled at the centres of a grid of ``step`` metres from its north-west corner.

    Args:
        col0, row0: the window's first column and row of that grid.
        width, height: samples east and south.
        step: metres between samples (a pixel's or a DSM cell's size).
        seed: the world.
        relief_m: the hills' relief, metres.
        colour: also the view from above (the albedo a renderer shades).
        season: a name of SEASONS: the land cover's colours (the DSM and DEM do not change).

    Returns:
        (RGB uint8 (height, width, 3) or None, DSM (height, width) float64, DEM (height, width) float64), heights
        in metres above the world's datum; a sample is the same in every window that holds it, to the bit.
    """
    us = (col0 + np.arange(width) + 0.5) * step
    vs = (row0 + np.arange(height) + 0.5) * step
    # nodes around the window, as far as a building's corner reaches from a point of it (its lot and more)
    m = int(np.ceil(2 * LOT / FIELD_STEP)) + 1
    i0, j0 = int(np.floor(us[0] / FIELD_STEP)) - m, int(np.floor(vs[0] / FIELD_STEP)) - m
    ni, nj = int(np.floor(us[-1] / FIELD_STEP)) - i0 + m + 2, int(np.floor(vs[-1] / FIELD_STEP)) - j0 + m + 2
    angles = road_angles(seed)
    lat = _field_lattice(i0, j0, ni, nj, seed, angles)
    waves = np.array(_waves(seed), np.float64)
    rgb = np.zeros((height, width, 3), np.uint8) if colour else np.zeros((1, 1, 3), np.uint8)
    dsm, dem = np.empty((height, width)), np.empty((height, width))
    _window(us, vs, int(seed), float(relief_m), waves, lat, i0, j0, angles, bool(colour), rgb, dsm, dem,
            SEASONS[season])
    return (rgb if colour else None), dsm, dem
