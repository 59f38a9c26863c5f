"""numba kernels behind :class:`~geoexplore.mapping.occupancy.OccupancyMap`.

Storage
-------
The map is a sparse set of 8×8×8 voxel *blocks* allocated on first touch.
``blocks[b, l]`` (int16) holds the quantised log-odds of voxel ``l`` of block ``b``
(``UNKNOWN`` = never observed). Blocks are found through an open-addressing hash
table (``tkeys`` int64 packed block coordinates, ``tvals`` int32 block index,
linear probing, load ≤ 1/2). Voxel keys are the global integers
``k = floor(x / res)`` (OctoMap's key minus 2^15); block coordinates are taken
relative to the domain's lowest key ``kmin``.

Insertion is OctoMap's ``insertPointCloud(discretize=False)``: every ray marks the
voxels it crosses in a per-scan scratch array (bit 1 = free, bit 2 = occupied), so
each voxel is updated at most once per scan and occupied wins; then one pass over
the touched blocks applies the log-odds updates. Rays are traced with
Amanatides & Woo's 3D DDA as in OctoMap's ``computeRayKeys`` (end voxel excluded).
"""

import numpy as np
from numba import njit

BLOCK_BITS = 3
BLOCK = 1 << BLOCK_BITS  # 8 voxels per block edge
BLOCK_MASK = BLOCK - 1
BLOCK_VOXELS = BLOCK**3  # 512
UNKNOWN = np.int16(-32768)
LOGODDS_SCALE = 4096.0  # int16 value = round(log-odds * 4096); range [-2, 3.51] fits

FLAG_FREE = np.uint8(1)
FLAG_OCC = np.uint8(2)
FLAG_CHANGED = np.uint8(4)


@njit(cache=True, inline="always")
def _hash(key, mask):
    # murmur3's 64-bit finaliser: packed keys of neighbouring blocks are consecutive
    h = np.uint64(key)
    h ^= h >> np.uint64(33)
    h *= np.uint64(0xFF51AFD7ED558CCD)
    h ^= h >> np.uint64(33)
    return np.int64(h & np.uint64(mask))


@njit(cache=True, inline="always")
def table_lookup(tkeys, tvals, key):
    """Block index of packed block ``key``, or -1."""
    mask = tkeys.shape[0] - 1
    h = _hash(key, mask)
    while True:
        k = tkeys[h]
        if k == key:
            return tvals[h]
        if k == -1:
            return -1
        h = (h + 1) & mask


@njit(cache=True, inline="always")
def _table_insert_new(tkeys, tvals, key, value):
    mask = tkeys.shape[0] - 1
    h = _hash(key, mask)
    while tkeys[h] != -1:
        h = (h + 1) & mask
    tkeys[h] = key
    tvals[h] = value


@njit(cache=True)
def rehash(bkeys, nblk, tkeys, tvals):
    """Fill the empty table ``tkeys``/``tvals`` with the first ``nblk`` blocks."""
    for b in range(nblk):
        _table_insert_new(tkeys, tvals, bkeys[b], b)


@njit(cache=True, inline="always")
def _get_or_add_block(tkeys, tvals, bkeys, nblk_arr, key):
    mask = tkeys.shape[0] - 1
    h = _hash(key, mask)
    while True:
        k = tkeys[h]
        if k == key:
            return tvals[h]
        if k == -1:
            b = nblk_arr[0]
            tkeys[h] = key
            tvals[h] = b
            bkeys[b] = key
            nblk_arr[0] = b + 1
            return b
        h = (h + 1) & mask


@njit(cache=True)
def trace_scan(starts, ends, end_occ, first, res, inv_res, half_res, kmin, kmax, nb,
               tkeys, tvals, bkeys, nblk_arr, blocks, block_slot, slot_block, nslot_arr, flags,
               max_new_blocks):
    """Mark the voxels of rays ``first..`` in the scratch ``flags``; resumable.

    Returns the index of the first ray not traced (``len(ends)`` when done). It
    stops early when fewer than ``max_new_blocks`` free block or slot entries
    remain, so the caller can grow the arrays and call again from there.
    Written with scalars only (no small arrays, no helper calls taking arrays in
    the inner loop) so the DDA state stays in registers.
    """
    n = ends.shape[0]
    bcap = bkeys.shape[0]
    tcap_half = tkeys.shape[0] // 2
    scap = flags.shape[0]
    nbx = nb[0]
    nby = nb[1]
    k0, k1, k2 = kmin[0], kmin[1], kmin[2]
    # domain extents relative to kmin
    R0, R1, R2 = kmax[0] - k0, kmax[1] - k1, kmax[2] - k2
    cached_key = np.int64(-1)
    slot = 0
    for i in range(first, n):
        nblk = nblk_arr[0]
        if nblk + max_new_blocks > bcap or nblk + max_new_blocks > tcap_half or \
                nslot_arr[0] + max_new_blocks > scap:
            return i
        sx_, sy_, sz_ = starts[i, 0], starts[i, 1], starts[i, 2]
        ex_, ey_, ez_ = ends[i, 0], ends[i, 1], ends[i, 2]
        # keys relative to kmin (OctoMap: floor(coord * 1/res))
        ex = np.int64(np.floor(ex_ * inv_res)) - k0
        ey = np.int64(np.floor(ey_ * inv_res)) - k1
        ez = np.int64(np.floor(ez_ * inv_res)) - k2
        rx = np.int64(np.floor(sx_ * inv_res)) - k0
        ry = np.int64(np.floor(sy_ * inv_res)) - k1
        rz = np.int64(np.floor(sz_ * inv_res)) - k2
        if end_occ[i]:
            # occupied end voxel (the caller checked it lies in the domain)
            bkey = (ex >> 3) + nbx * ((ey >> 3) + nby * (ez >> 3))
            if bkey != cached_key:
                blk = _get_or_add_block(tkeys, tvals, bkeys, nblk_arr, bkey)
                s = block_slot[blk]
                if s < 0:
                    s = nslot_arr[0]
                    block_slot[blk] = s
                    slot_block[s] = blk
                    nslot_arr[0] = s + 1
                cached_key = bkey
                slot = s
            flags[slot, (ex & 7) + 8 * (ey & 7) + 64 * (ez & 7)] |= FLAG_OCC
        if rx == ex and ry == ey and rz == ez:
            continue  # same cell: no free space (OctoMap returns an empty ray)
        if rx < 0 or rx > R0 or ry < 0 or ry > R1 or rz < 0 or rz > R2:
            continue
        # direction and length in float32 as OctoMap's point3d arithmetic does (computeRayKeys),
        # so ties between voxel borders break the same way; borders and tMax in double, as there
        fdx = np.float32(ex_) - np.float32(sx_)
        fdy = np.float32(ey_) - np.float32(sy_)
        fdz = np.float32(ez_) - np.float32(sz_)
        flen = np.float32(np.sqrt(np.float64(fdx * fdx + fdy * fdy + fdz * fdz)))
        if flen <= 0:
            continue
        dx = np.float64(fdx / flen)
        dy = np.float64(fdy / flen)
        dz = np.float64(fdz / flen)
        length = np.float64(flen)
        # step, tMax (distance to the first border), tDelta (distance between borders) per axis
        stx = 1 if dx > 0.0 else (-1 if dx < 0.0 else 0)
        sty = 1 if dy > 0.0 else (-1 if dy < 0.0 else 0)
        stz = 1 if dz > 0.0 else (-1 if dz < 0.0 else 0)
        if stx != 0:
            tmx = ((rx + k0 + 0.5) * res + stx * half_res - sx_) / dx
            tdx = res / abs(dx)
        else:
            tmx = np.inf
            tdx = np.inf
        if sty != 0:
            tmy = ((ry + k1 + 0.5) * res + sty * half_res - sy_) / dy
            tdy = res / abs(dy)
        else:
            tmy = np.inf
            tdy = np.inf
        if stz != 0:
            tmz = ((rz + k2 + 0.5) * res + stz * half_res - sz_) / dz
            tdz = res / abs(dz)
        else:
            tmz = np.inf
            tdz = np.inf
        # local coordinate at which a step enters the next block
        wx = 0 if stx > 0 else 7
        wy = 0 if sty > 0 else 7
        wz = 0 if stz > 0 else 7
        bkey = (rx >> 3) + nbx * ((ry >> 3) + nby * (rz >> 3))
        new_block = True
        # the origin voxel is free, then every voxel the ray enters before the end voxel
        while True:
            if new_block:
                if bkey != cached_key:
                    blk = _get_or_add_block(tkeys, tvals, bkeys, nblk_arr, bkey)
                    s = block_slot[blk]
                    if s < 0:
                        s = nslot_arr[0]
                        block_slot[blk] = s
                        slot_block[s] = blk
                        nslot_arr[0] = s + 1
                    cached_key = bkey
                    slot = s
                new_block = False
            flags[slot, (rx & 7) + 8 * (ry & 7) + 64 * (rz & 7)] |= FLAG_FREE
            # OctoMap's tie-break order for the smallest tMax
            if tmx < tmy:
                if tmx < tmz:
                    rx += stx
                    tmx += tdx
                    if rx < 0 or rx > R0:
                        break  # the ray leaves the domain: clipped to Omega
                    if (rx & 7) == wx:
                        new_block = True
                else:
                    rz += stz
                    tmz += tdz
                    if rz < 0 or rz > R2:
                        break
                    if (rz & 7) == wz:
                        new_block = True
            else:
                if tmy < tmz:
                    ry += sty
                    tmy += tdy
                    if ry < 0 or ry > R1:
                        break
                    if (ry & 7) == wy:
                        new_block = True
                else:
                    rz += stz
                    tmz += tdz
                    if rz < 0 or rz > R2:
                        break
                    if (rz & 7) == wz:
                        new_block = True
            if rx == ex and ry == ey and rz == ez:
                break
            if min(tmx, min(tmy, tmz)) > length:
                break
            if new_block:
                bkey = (rx >> 3) + nbx * ((ry >> 3) + nby * (rz >> 3))
    return n


@njit(cache=True)
def apply_scan(blocks, block_slot, slot_block, nslot, flags, hit, miss, lo_clamp, hi_clamp):
    """Apply one scan's marks: occupied wins, one update per voxel, clamped.

    Returns (n_updated, n_changed, d_occupied, d_free). Voxels whose state
    (unknown / free / occupied) changed get ``FLAG_CHANGED`` and their old state
    + 1 in bits 3-4 of ``flags``. ``block_slot`` is reset for the touched blocks.
    """
    n_upd = 0
    n_chg = 0
    d_occ = 0
    d_free = 0
    for s in range(nslot):
        blk = slot_block[s]
        block_slot[blk] = -1
        for lidx in range(BLOCK_VOXELS):
            f = flags[s, lidx]
            if f == 0:
                continue
            n_upd += 1
            old = blocks[blk, lidx]
            if old == UNKNOWN:
                v = 0
                old_state = -1
            else:
                v = np.int32(old)
                old_state = 1 if old > 0 else 0
            if f & FLAG_OCC:
                v += hit
            else:
                v += miss
            if v < lo_clamp:
                v = lo_clamp
            elif v > hi_clamp:
                v = hi_clamp
            blocks[blk, lidx] = np.int16(v)
            new_state = 1 if v > 0 else 0
            if new_state != old_state:
                n_chg += 1
                flags[s, lidx] = np.uint8(FLAG_CHANGED | ((old_state + 1) << 3))
                if old_state == 1:
                    d_occ -= 1
                elif old_state == 0:
                    d_free -= 1
                if new_state == 1:
                    d_occ += 1
                else:
                    d_free += 1
            else:
                flags[s, lidx] = np.uint8(0)
    return n_upd, n_chg, d_occ, d_free


@njit(cache=True)
def gather_changed(bkeys, slot_block, nslot, flags, n_changed, kmin, nb, blocks):
    """Global keys (n, 3), old and new states (n,) int8 of the voxels flagged as changed."""
    keys = np.empty((n_changed, 3), np.int64)
    old = np.empty(n_changed, np.int8)
    new = np.empty(n_changed, np.int8)
    j = 0
    nbx = nb[0]
    nby = nb[1]
    for s in range(nslot):
        blk = slot_block[s]
        bkey = bkeys[blk]
        bx = bkey % nbx
        by = (bkey // nbx) % nby
        bz = bkey // (nbx * nby)
        for lidx in range(BLOCK_VOXELS):
            f = flags[s, lidx]
            if f & FLAG_CHANGED:
                keys[j, 0] = kmin[0] + (bx << 3) + (lidx & 7)
                keys[j, 1] = kmin[1] + (by << 3) + ((lidx >> 3) & 7)
                keys[j, 2] = kmin[2] + (bz << 3) + (lidx >> 6)
                old[j] = np.int8((f >> 3) - 1)
                new[j] = np.int8(1 if blocks[blk, lidx] > 0 else 0)
                j += 1
    return keys, old, new


@njit(cache=True)
def values_at_keys(keys, kmin, kmax, nb, tkeys, tvals, blocks):
    """int16 stored values at global keys (n, 3); ``UNKNOWN`` outside the domain or unobserved."""
    n = keys.shape[0]
    out = np.empty(n, np.int16)
    nbx = nb[0]
    nby = nb[1]
    cached_key = np.int64(-2)
    blk = -1
    for i in range(n):
        x = keys[i, 0]
        y = keys[i, 1]
        z = keys[i, 2]
        if x < kmin[0] or x > kmax[0] or y < kmin[1] or y > kmax[1] or z < kmin[2] or z > kmax[2]:
            out[i] = UNKNOWN
            continue
        rx = x - kmin[0]
        ry = y - kmin[1]
        rz = z - kmin[2]
        bkey = (rx >> 3) + nbx * ((ry >> 3) + nby * (rz >> 3))
        if bkey != cached_key:
            # table_lookup written out: helper calls taking arrays cost a refcount round trip
            hmask = tkeys.shape[0] - 1
            hh = np.uint64(bkey)
            hh ^= hh >> np.uint64(33)
            hh *= np.uint64(0xFF51AFD7ED558CCD)
            hh ^= hh >> np.uint64(33)
            hpos = np.int64(hh & np.uint64(hmask))
            blk = -1
            while True:
                hk_ = tkeys[hpos]
                if hk_ == bkey:
                    blk = tvals[hpos]
                    break
                if hk_ == -1:
                    break
                hpos = (hpos + 1) & hmask
            cached_key = bkey
        if blk < 0:
            out[i] = UNKNOWN
        else:
            out[i] = blocks[blk, (rx & 7) + 8 * (ry & 7) + 64 * (rz & 7)]
    return out


@njit(cache=True)
def dense_states(klo, shape, kmin, kmax, nb, tkeys, tvals, blocks):
    """(nx, ny, nz) int8 states of the box of voxels ``klo .. klo + shape - 1`` (global keys).

    -1 unknown (also outside the domain), 0 free, 1 occupied: ``state_at_keys`` of
    every key of the box, without materialising the keys (one block lookup per run
    of voxels that share a block).
    """
    out = np.empty((shape[0], shape[1], shape[2]), np.int8)
    nbx = nb[0]
    nby = nb[1]
    cached_key = np.int64(-2)
    blk = np.int64(-1)
    for i in range(shape[0]):
        x = klo[0] + i
        for j in range(shape[1]):
            y = klo[1] + j
            for k in range(shape[2]):
                z = klo[2] + k
                if x < kmin[0] or x > kmax[0] or y < kmin[1] or y > kmax[1] or z < kmin[2] or z > kmax[2]:
                    out[i, j, k] = -1
                    continue
                rx = x - kmin[0]
                ry = y - kmin[1]
                rz = z - kmin[2]
                bkey = (rx >> 3) + nbx * ((ry >> 3) + nby * (rz >> 3))
                if bkey != cached_key:
                    cached_key = bkey
                    blk = table_lookup(tkeys, tvals, bkey)
                if blk < 0:
                    out[i, j, k] = -1
                else:
                    v = blocks[blk, (rx & 7) + 8 * (ry & 7) + 64 * (rz & 7)]
                    if v == UNKNOWN:
                        out[i, j, k] = -1
                    elif v > 0:
                        out[i, j, k] = 1
                    else:
                        out[i, j, k] = 0
    return out


@njit(cache=True)
def keys_of_points(points, inv_res):
    """Global voxel keys floor(x / res), (n, 3) int64.

    Like OctoMap (float32 ``point3d`` times 1/res in double), coordinates are
    rounded to float32 first, so queries agree with insertion on voxel boundaries.
    """
    n = points.shape[0]
    out = np.empty((n, 3), np.int64)
    for i in range(n):
        for a in range(3):
            out[i, a] = np.int64(np.floor(np.float64(np.float32(points[i, a])) * inv_res))
    return out


@njit(cache=True)
def select_voxels(bkeys, nblk, blocks, kmin, nb, which):
    """Global keys (n, 3) and values (n,) of the known voxels: which = 1 occupied, 0 free, 2 both."""
    nbx = nb[0]
    nby = nb[1]
    count = 0
    for b in range(nblk):
        for lidx in range(BLOCK_VOXELS):
            v = blocks[b, lidx]
            if v == UNKNOWN:
                continue
            if which == 2 or (which == 1 and v > 0) or (which == 0 and v <= 0):
                count += 1
    keys = np.empty((count, 3), np.int64)
    vals = np.empty(count, np.int16)
    j = 0
    for b in range(nblk):
        bkey = bkeys[b]
        bx = bkey % nbx
        by = (bkey // nbx) % nby
        bz = bkey // (nbx * nby)
        for lidx in range(BLOCK_VOXELS):
            v = blocks[b, lidx]
            if v == UNKNOWN:
                continue
            if which == 2 or (which == 1 and v > 0) or (which == 0 and v <= 0):
                keys[j, 0] = kmin[0] + (bx << 3) + (lidx & 7)
                keys[j, 1] = kmin[1] + (by << 3) + ((lidx >> 3) & 7)
                keys[j, 2] = kmin[2] + (bz << 3) + (lidx >> 6)
                vals[j] = v
                j += 1
    return keys, vals


@njit(cache=True)
def distance_kernel(points, offsets, lower_bounds, res, inv_res, kmin, kmax, nb, tkeys, tvals, blocks,
                    unknown_is_obstacle, max_distance):
    """Distance from each point to the nearest obstacle voxel *box* (0 inside one), capped at max_distance.

    ``offsets`` (m, 3) are voxel offsets sorted by ``lower_bounds`` (m,), the
    smallest box distance any point of the query voxel can have to that voxel,
    so the search stops once the bound reaches the best distance found.
    """
    n = points.shape[0]
    out = np.empty(n, np.float64)
    nbx = nb[0]
    nby = nb[1]
    half = 0.5 * res
    for i in range(n):
        px = points[i, 0]
        py = points[i, 1]
        pz = points[i, 2]
        qx = np.int64(np.floor(np.float64(np.float32(px)) * inv_res))
        qy = np.int64(np.floor(np.float64(np.float32(py)) * inv_res))
        qz = np.int64(np.floor(np.float64(np.float32(pz)) * inv_res))
        best = max_distance
        cached_key = np.int64(-2)
        blk = -1
        for j in range(offsets.shape[0]):
            if lower_bounds[j] >= best:
                break
            x = qx + offsets[j, 0]
            y = qy + offsets[j, 1]
            z = qz + offsets[j, 2]
            inside = not (x < kmin[0] or x > kmax[0] or y < kmin[1] or y > kmax[1] or z < kmin[2] or z > kmax[2])
            if inside:
                rx = x - kmin[0]
                ry = y - kmin[1]
                rz = z - kmin[2]
                bkey = (rx >> 3) + nbx * ((ry >> 3) + nby * (rz >> 3))
                if bkey != cached_key:
                    # table_lookup written out: helper calls taking arrays cost a refcount round trip
                    hmask = tkeys.shape[0] - 1
                    hh = np.uint64(bkey)
                    hh ^= hh >> np.uint64(33)
                    hh *= np.uint64(0xFF51AFD7ED558CCD)
                    hh ^= hh >> np.uint64(33)
                    hpos = np.int64(hh & np.uint64(hmask))
                    blk = -1
                    while True:
                        hk_ = tkeys[hpos]
                        if hk_ == bkey:
                            blk = tvals[hpos]
                            break
                        if hk_ == -1:
                            break
                        hpos = (hpos + 1) & hmask
                    cached_key = bkey
                if blk < 0:
                    v = UNKNOWN
                else:
                    v = blocks[blk, (rx & 7) + 8 * (ry & 7) + 64 * (rz & 7)]
            else:
                v = UNKNOWN
            if v == UNKNOWN:
                if not unknown_is_obstacle:
                    continue
            elif v <= 0:
                continue
            # point-to-box distance
            dx = max(abs(px - (x + 0.5) * res) - half, 0.0)
            dy = max(abs(py - (y + 0.5) * res) - half, 0.0)
            dz = max(abs(pz - (z + 0.5) * res) - half, 0.0)
            dd = np.sqrt(dx * dx + dy * dy + dz * dz)
            if dd < best:
                best = dd
        out[i] = best
    return out


@njit(cache=True, inline="always")
def _segment_blocked(sx, sy, sz, ex, ey, ez, res, inv_res, kmin, kmax, nb, tkeys, tvals, blocks, block_unknown,
                     skip_end):
    """True when the DDA from (sx, sy, sz) to (ex, ey, ez) meets an occupied (or unknown) voxel."""
    s = (sx, sy, sz)
    e = (ex, ey, ez)
    k = np.empty(3, np.int64)
    ke = np.empty(3, np.int64)
    step = np.empty(3, np.int64)
    tmax = np.empty(3, np.float64)
    tdelta = np.empty(3, np.float64)
    d = np.empty(3, np.float64)
    half = 0.5 * res
    nbx = nb[0]
    nby = nb[1]
    length = 0.0
    for a in range(3):
        k[a] = np.int64(np.floor(s[a] * inv_res))
        ke[a] = np.int64(np.floor(e[a] * inv_res))
        d[a] = e[a] - s[a]
        length += d[a] * d[a]
    length = np.sqrt(length)
    if length > 0:
        for a in range(3):
            d[a] /= length
    for a in range(3):
        step[a] = 1 if d[a] > 0 else (-1 if d[a] < 0 else 0)
        if step[a] != 0:
            tmax[a] = ((k[a] + 0.5) * res + step[a] * half - s[a]) / d[a]
            tdelta[a] = res / abs(d[a])
        else:
            tmax[a] = np.inf
            tdelta[a] = np.inf
    cached_key = np.int64(-2)
    blk = -1
    while True:
        at_end = k[0] == ke[0] and k[1] == ke[1] and k[2] == ke[2]
        if at_end and skip_end:
            return False
        if k[0] < kmin[0] or k[0] > kmax[0] or k[1] < kmin[1] or k[1] > kmax[1] or \
                k[2] < kmin[2] or k[2] > kmax[2]:
            v = UNKNOWN
        else:
            rx = k[0] - kmin[0]
            ry = k[1] - kmin[1]
            rz = k[2] - kmin[2]
            bkey = (rx >> 3) + nbx * ((ry >> 3) + nby * (rz >> 3))
            if bkey != cached_key:
                # table_lookup written out: helper calls taking arrays cost a refcount round trip
                hmask = tkeys.shape[0] - 1
                hh = np.uint64(bkey)
                hh ^= hh >> np.uint64(33)
                hh *= np.uint64(0xFF51AFD7ED558CCD)
                hh ^= hh >> np.uint64(33)
                hpos = np.int64(hh & np.uint64(hmask))
                blk = -1
                while True:
                    hk_ = tkeys[hpos]
                    if hk_ == bkey:
                        blk = tvals[hpos]
                        break
                    if hk_ == -1:
                        break
                    hpos = (hpos + 1) & hmask
                cached_key = bkey
            v = UNKNOWN if blk < 0 else blocks[blk, (rx & 7) + 8 * (ry & 7) + 64 * (rz & 7)]
        if (v != UNKNOWN and v > 0) or (v == UNKNOWN and block_unknown):
            return True
        if at_end:
            return False
        if tmax[0] < tmax[1]:
            dim = 0 if tmax[0] < tmax[2] else 2
        else:
            dim = 1 if tmax[1] < tmax[2] else 2
        if tmax[dim] > length:
            # numerically past the end without meeting its key: the end voxel is next
            if skip_end:
                return False
            k[0] = ke[0]
            k[1] = ke[1]
            k[2] = ke[2]
            continue
        k[dim] += step[dim]
        tmax[dim] += tdelta[dim]


@njit(cache=True)
def segment_first_hit(starts, ends, res, inv_res, kmin, kmax, nb, tkeys, tvals, blocks, block_unknown, skip_end):
    """(n,) bool: the DDA from each start to its end crosses an occupied (or, optionally, unknown) voxel.

    ``skip_end``: the end voxel itself is not tested (visibility of a target voxel).
    """
    n = starts.shape[0]
    out = np.zeros(n, np.bool_)
    for i in range(n):
        out[i] = _segment_blocked(starts[i, 0], starts[i, 1], starts[i, 2], ends[i, 0], ends[i, 1], ends[i, 2],
                                  res, inv_res, kmin, kmax, nb, tkeys, tvals, blocks, block_unknown, skip_end)
    return out


@njit(cache=True, inline="always")
def camera_at(px, py, pz, yaw, R_bc, t_bc, rwc):
    """Camera of a body at (px, py, pz) m with heading ``yaw`` rad: fills ``rwc`` (3, 3) with R_wc, returns its centre.

    R_wb = Rz(yaw), R_wc = R_wb R_bc and t_wc = p + R_wb t_bc; shared by the gain kernels.
    """
    c = np.cos(yaw)
    s = np.sin(yaw)
    for a in range(3):
        rwc[0, a] = c * R_bc[0, a] - s * R_bc[1, a]
        rwc[1, a] = s * R_bc[0, a] + c * R_bc[1, a]
        rwc[2, a] = R_bc[2, a]
    return px + c * t_bc[0] - s * t_bc[1], py + s * t_bc[0] + c * t_bc[1], pz + t_bc[2]


@njit(cache=True, inline="always")
def in_view(rx, ry, rz, rwc, r2max, min_depth, intr, tol):
    """Whether the world offset (rx, ry, rz) m from the camera centre projects into the image.

    Within range (|r|^2 <= r2max), in front (depth > min_depth) and inside the image widened
    by ``tol`` pixels; ``rwc`` is R_wc (3, 3), ``intr`` = (fx, fy, cx, cy, width, height).
    """
    if rx * rx + ry * ry + rz * rz > r2max:
        return False
    # p_cam = R_wc^T r
    pcx = rwc[0, 0] * rx + rwc[1, 0] * ry + rwc[2, 0] * rz
    pcy = rwc[0, 1] * rx + rwc[1, 1] * ry + rwc[2, 1] * rz
    pcz = rwc[0, 2] * rx + rwc[1, 2] * ry + rwc[2, 2] * rz
    if pcz <= min_depth:
        return False
    u = intr[0] * pcx / pcz + intr[2]
    v = intr[1] * pcy / pcz + intr[3]
    return not (u < -0.5 - tol or u > intr[4] - 0.5 + tol or v < -0.5 - tol or v > intr[5] - 0.5 + tol)


@njit(cache=True, inline="always")
def _dda_start(ox, oy, oz, tx, ty, tz, res, inv_res, k0, k1, k2):
    """Set-up of the 3D DDA from (ox, oy, oz) to (tx, ty, tz), metres (Amanatides & Woo).

    Returns (length m, start voxel kx ky kz and end voxel ex ey ez relative to the key
    origin (k0, k1, k2), steps stx sty stz in {-1, 0, 1}, ray parameters tmx tmy tmz of the
    next voxel boundaries and their increments tdx tdy tdz, metres); length 0 when the
    points coincide (the rest is then meaningless).
    """
    rx = tx - ox
    ry = ty - oy
    rz = tz - oz
    length = np.sqrt(rx * rx + ry * ry + rz * rz)
    z = np.int64(0)
    if length <= 0.0:
        return 0.0, z, z, z, z, z, z, z, z, z, np.inf, np.inf, np.inf, np.inf, np.inf, np.inf
    half = 0.5 * res
    dx = rx / length
    dy = ry / length
    dz = rz / length
    kx = np.int64(np.floor(ox * inv_res)) - k0
    ky = np.int64(np.floor(oy * inv_res)) - k1
    kz = np.int64(np.floor(oz * inv_res)) - k2
    ex = np.int64(np.floor(tx * inv_res)) - k0
    ey = np.int64(np.floor(ty * inv_res)) - k1
    ez = np.int64(np.floor(tz * inv_res)) - k2
    stx = np.int64(1) if dx > 0 else (np.int64(-1) if dx < 0 else z)
    sty = np.int64(1) if dy > 0 else (np.int64(-1) if dy < 0 else z)
    stz = np.int64(1) if dz > 0 else (np.int64(-1) if dz < 0 else z)
    tmx = ((kx + k0 + 0.5) * res + stx * half - ox) / dx if stx != 0 else np.inf
    tmy = ((ky + k1 + 0.5) * res + sty * half - oy) / dy if sty != 0 else np.inf
    tmz = ((kz + k2 + 0.5) * res + stz * half - oz) / dz if stz != 0 else np.inf
    tdx = res / abs(dx) if stx != 0 else np.inf
    tdy = res / abs(dy) if sty != 0 else np.inf
    tdz = res / abs(dz) if stz != 0 else np.inf
    return length, kx, ky, kz, ex, ey, ez, stx, sty, stz, tmx, tmy, tmz, tdx, tdy, tdz


@njit(cache=True, inline="always")
def _dda_step(kx, ky, kz, stx, sty, stz, tmx, tmy, tmz, tdx, tdy, tdz, length):
    """One DDA step across the nearest voxel boundary; returns (past the end, kx, ky, kz, tmx, tmy, tmz).

    "Past the end" means the boundary lies beyond ``length``: numerically the end voxel is next.
    """
    if tmx < tmy:
        if tmx < tmz:
            if tmx > length:
                return True, kx, ky, kz, tmx, tmy, tmz
            return False, kx + stx, ky, kz, tmx + tdx, tmy, tmz
    elif tmy < tmz:
        if tmy > length:
            return True, kx, ky, kz, tmx, tmy, tmz
        return False, kx, ky + sty, kz, tmx, tmy + tdy, tmz
    if tmz > length:
        return True, kx, ky, kz, tmx, tmy, tmz
    return False, kx, ky, kz + stz, tmx, tmy, tmz + tdz


@njit(cache=True, inline="always")
def line_of_sight_free(ox, oy, oz, tx, ty, tz, res, inv_res, k0, k1, k2, R0, R1, R2, nbx, nby, hmask, tkeys, tvals,
                       blocks) -> bool:
    """True when the voxel walk (3D DDA) from (ox, oy, oz) to (tx, ty, tz) passes free voxels only.

    The end voxel is excluded; unknown, occupied and outside-the-domain voxels block. Scalars
    only, and inlined: a helper taking the map's arrays as a real call costs a refcount round
    trip per array, which dominated the gain loops (``view_gains`` and the viewpoint layer's
    branch and bound both call this). ``k0..k2`` = kmin, ``R0..R2`` = kmax - kmin, ``nbx, nby``
    the block grid, ``hmask`` the hash table's mask.
    """
    length, kx, ky, kz, ex, ey, ez, stx, sty, stz, tmx, tmy, tmz, tdx, tdy, tdz = _dda_start(
        ox, oy, oz, tx, ty, tz, res, inv_res, k0, k1, k2)
    if length <= 0.0:
        return False
    cached = np.int64(-2)
    blk = np.int64(-1)
    while True:
        if kx == ex and ky == ey and kz == ez:
            return True
        if kx < 0 or kx > R0 or ky < 0 or ky > R1 or kz < 0 or kz > R2:
            return False  # outside the domain counts as unknown
        bkey = (kx >> 3) + nbx * ((ky >> 3) + nby * (kz >> 3))
        if bkey != cached:
            cached = bkey
            hh = np.uint64(bkey)
            hh ^= hh >> np.uint64(33)
            hh *= np.uint64(0xFF51AFD7ED558CCD)
            hh ^= hh >> np.uint64(33)
            hpos = np.int64(hh & np.uint64(hmask))
            blk = -1
            while True:
                hk_ = tkeys[hpos]
                if hk_ == bkey:
                    blk = tvals[hpos]
                    break
                if hk_ == -1:
                    break
                hpos = (hpos + 1) & hmask
        if blk < 0:
            return False
        v = blocks[blk, (kx & 7) + 8 * (ky & 7) + 64 * (kz & 7)]
        if v == UNKNOWN or v > 0:
            return False
        past, kx, ky, kz, tmx, tmy, tmz = _dda_step(kx, ky, kz, stx, sty, stz, tmx, tmy, tmz, tdx, tdy, tdz, length)
        if past:
            return True  # numerically past the end: the end voxel is next


@njit(cache=True)
def view_gains(cand, yaw, t_lo, t_hi, targets, R_bc, t_bc, intr, max_range, res, inv_res, kmin, kmax, nb, tkeys,
               tvals, blocks):
    """(c,) int64 number of targets ``targets[t_lo[i]:t_hi[i]]`` (points, metres) candidate i sees.

    Body pose: position ``cand[i]``, heading ``yaw[i]``, level. Camera =
    body @ (R_bc, t_bc), pinhole ``intr = (fx, fy, cx, cy, width, height)`` without
    distortion. A target counts when it is in front, projects into the image,
    lies within ``max_range`` and the ray to it passes free voxels only (its own
    voxel excluded).
    """
    nc = cand.shape[0]
    out = np.zeros(nc, np.int64)
    r2max = max_range * max_range
    k0, k1, k2 = kmin[0], kmin[1], kmin[2]
    R0, R1, R2 = kmax[0] - k0, kmax[1] - k1, kmax[2] - k2
    nbx, nby = nb[0], nb[1]
    hmask = tkeys.shape[0] - 1
    rwc = np.empty((3, 3))
    for i in range(nc):
        ox, oy, oz = camera_at(cand[i, 0], cand[i, 1], cand[i, 2], yaw[i], R_bc, t_bc, rwc)
        g = 0
        for j in range(t_lo[i], t_hi[i]):
            if not in_view(targets[j, 0] - ox, targets[j, 1] - oy, targets[j, 2] - oz, rwc, r2max, 1e-9, intr, 0.0):
                continue
            # line of sight through free voxels only, the target's own voxel excluded
            if line_of_sight_free(ox, oy, oz, targets[j, 0], targets[j, 1], targets[j, 2], res, inv_res, k0, k1, k2,
                                  R0, R1, R2, nbx, nby, hmask, tkeys, tvals, blocks):
                g += 1
        out[i] = g
    return out


# Dense bit sets over the domain (free_bits) up to this many voxels (32 MB a set); the block hash beyond
# (a city-block Ω at 0.1 m), so the map's memory stays proportional to what it has observed.
MAX_BITSET_VOXELS = 2**28


@njit(cache=True)
def free_bits(bkeys, nblk, blocks, kmin, kmax, nb):
    """The map's free voxels as a dense bit set over the domain, for many line-of-sight walks.

    Bit ``lin = rx + nx (ry + ny rz)`` (``r = key - kmin``, ``n = kmax - kmin + 1``)
    of the returned (ceil(nx ny nz / 8),) uint8 array is set when that voxel is
    known free (stored value <= 0). One bit per voxel of Ω: 0.84 MB for testworld
    at 0.2 m, 32 kB for the room; building it reads every allocated block once.
    """
    nx = kmax[0] - kmin[0] + 1
    ny = kmax[1] - kmin[1] + 1
    nz = kmax[2] - kmin[2] + 1
    bits = np.zeros((nx * ny * nz + 7) >> 3, np.uint8)
    nbx = nb[0]
    nby = nb[1]
    for b in range(nblk):
        bkey = bkeys[b]
        bx = (bkey % nbx) << 3
        by = ((bkey // nbx) % nby) << 3
        bz = (bkey // (nbx * nby)) << 3
        wx = min(8, nx - bx)  # the block's voxels inside the domain along x
        for lz in range(min(8, nz - bz)):
            for ly in range(min(8, ny - by)):
                # one x row of the block is 8 consecutive bits: gather them, then write one or two bytes
                row = 8 * ly + 64 * lz
                byte = 0
                for lx in range(wx):
                    v = blocks[b, row + lx]
                    if v != UNKNOWN and v <= 0:
                        byte |= 1 << lx
                if byte == 0:
                    continue
                lin = bx + nx * (by + ly + ny * (bz + lz))
                sh = lin & 7
                bits[lin >> 3] |= np.uint8((byte << sh) & 0xFF)
                if sh and byte >> (8 - sh):
                    bits[(lin >> 3) + 1] |= np.uint8(byte >> (8 - sh))
    return bits


@njit(cache=True, inline="always")
def line_of_sight_bits(ox, oy, oz, tx, ty, tz, res, inv_res, k0, k1, k2, R0, R1, R2, bits):
    """:func:`line_of_sight_free` on a :func:`free_bits` set: the same walk, the same answer.

    The voxel sequence, the end test and the domain test are those of
    ``line_of_sight_free`` (the same float expressions); only the lookup of a
    voxel's state differs (one bit instead of a block hash and a block read).
    """
    length, kx, ky, kz, ex, ey, ez, stx, sty, stz, tmx, tmy, tmz, tdx, tdy, tdz = _dda_start(
        ox, oy, oz, tx, ty, tz, res, inv_res, k0, k1, k2)
    if length <= 0.0:
        return False
    nx = R0 + 1
    nxy = nx * (R1 + 1)
    while True:
        if kx == ex and ky == ey and kz == ez:
            return True
        if kx < 0 or kx > R0 or ky < 0 or ky > R1 or kz < 0 or kz > R2:
            return False  # outside the domain counts as unknown
        lin = kx + nx * ky + nxy * kz
        if not (bits[lin >> 3] >> (lin & 7)) & 1:
            return False
        past, kx, ky, kz, tmx, tmy, tmz = _dda_step(kx, ky, kz, stx, sty, stz, tmx, tmy, tmz, tdx, tdy, tdz, length)
        if past:
            return True  # numerically past the end: the end voxel is next


@njit(cache=True, inline="always")
def _blocked_near_target(ox, oy, oz, tx, ty, tz, res, inv_res, k0, k1, k2, R0, R1, R2, bits, max_samples):
    """True when the segment certainly passes a voxel that is not free (so the walk returns False).

    Samples the segment from the target backwards, one voxel size apart, at most
    ``max_samples`` points: most blocked sight lines end in unknown space a few
    voxels before their target, which the forward walk reaches last. A sample
    counts only when it lies inside its voxel by more than 1e-6 of a voxel on
    every axis and that voxel is not the target's: the walk's voxel sequence
    (crossing times accurate to ~1e-14 m) then certainly contains it, before the
    target's voxel, so this test never claims a line the walk finds free. False
    means "not proven", never "free".
    """
    rx = tx - ox
    ry = ty - oy
    rz = tz - oz
    length = np.sqrt(rx * rx + ry * ry + rz * rz)
    if length <= 0.0:
        return False
    dx = rx / length
    dy = ry / length
    dz = rz / length
    ex = np.int64(np.floor(tx * inv_res)) - k0
    ey = np.int64(np.floor(ty * inv_res)) - k1
    ez = np.int64(np.floor(tz * inv_res)) - k2
    nx = R0 + 1
    nxy = nx * (R1 + 1)
    eps = 1e-6
    s = length - res
    k = 0
    while s > 0.0 and k < max_samples:
        k += 1
        fx = (ox + s * dx) * inv_res
        fy = (oy + s * dy) * inv_res
        fz = (oz + s * dz) * inv_res
        s -= res
        ix = np.floor(fx)
        iy = np.floor(fy)
        iz = np.floor(fz)
        if (fx - ix < eps or fx - ix > 1.0 - eps or fy - iy < eps or fy - iy > 1.0 - eps or fz - iz < eps
                or fz - iz > 1.0 - eps):
            continue  # too close to a voxel face: the walk may take the neighbour
        kx = np.int64(ix) - k0
        ky = np.int64(iy) - k1
        kz = np.int64(iz) - k2
        if kx == ex and ky == ey and kz == ez:
            continue
        if kx < 0 or kx > R0 or ky < 0 or ky > R1 or kz < 0 or kz > R2:
            return True
        lin = kx + nx * ky + nxy * kz
        if not (bits[lin >> 3] >> (lin & 7)) & 1:
            return True
    return False


@njit(cache=True, inline="always")
def sight_free_bits(ox, oy, oz, tx, ty, tz, res, inv_res, k0, k1, k2, R0, R1, R2, bits) -> bool:
    """:func:`line_of_sight_bits`, tried first for a certain block near the target (``_blocked_near_target``).

    The same answer as the walk alone: most lines that fail are blocked a few voxels before
    their target, where the backward samples find it before the forward walk would.
    """
    if _blocked_near_target(ox, oy, oz, tx, ty, tz, res, inv_res, k0, k1, k2, R0, R1, R2, bits, 12):
        return False
    return line_of_sight_bits(ox, oy, oz, tx, ty, tz, res, inv_res, k0, k1, k2, R0, R1, R2, bits)
