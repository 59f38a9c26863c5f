"""numba kernels for :mod:`geoexplore.mapping.frontiers` and :mod:`geoexplore.mapping.viewpoints`.

The frontier set is a block-sparse label grid over the domain: a dense block
index ``bidx`` (one int32 per 4 x 4 x 4 voxel block of the domain, -1 = no
frontier voxel in the block) into label blocks ``lab`` (b, 64) int32, where
``NONE`` (-2) marks a voxel that is not a frontier, -1 a frontier voxel not yet
labelled and a value >= 0 its component label. A lookup is two array reads
(no hashing, neighbours mostly share a block); blocks whose last frontier voxel
goes are recycled through the free stack ``fstack``. ``fmask`` (b,) uint64 holds
one bit per voxel of each label block, set for frontier voxels: 8 bytes a block
instead of the labels' 256, so the component search tests neighbours in a table
that stays in cache and reads the labels only of the voxels it visits. ``meta`` is
``[n_frontier_voxels, blocks ever used, free blocks on the stack]``.
Voxels are named by their linear domain key ``lin = rx + nx (ry + ny rz)``
(``r = k - kmin``).
"""

import numpy as np
from numba import njit

from geoexplore.mapping.raycast import UNKNOWN, camera_at, in_view, line_of_sight_free, sight_free_bits, table_lookup

NONE = np.int32(-2)
BLOCK_SHIFT = 2  # 4 voxels per block side: frontier voxels lie on surfaces, small blocks waste less
BLOCK_VOXELS = 64


def grid_shape(kmin, kmax) -> tuple:
    """(nbx, nby, nbz) label blocks covering the domain keys ``kmin..kmax``."""
    n = np.asarray(kmax, np.int64) - np.asarray(kmin, np.int64) + 1
    return tuple(int(v) for v in (n + (1 << BLOCK_SHIFT) - 1) >> BLOCK_SHIFT)


@njit(cache=True, inline="always")
def _glab(x, y, z, nbx, nby, bidx, lab):
    """Label at relative key (x, y, z) inside the domain (``NONE`` if not a frontier voxel)."""
    b = bidx[(x >> 2) + nbx * ((y >> 2) + nby * (z >> 2))]
    if b < 0:
        return NONE
    return lab[b, (x & 3) + 4 * (y & 3) + 16 * (z & 3)]


@njit(cache=True, inline="always")
def _gadd(x, y, z, nbx, nby, bidx, lab, fmask, bcount, fstack, meta):
    """Mark (x, y, z) a frontier voxel with label -1; the caller made sure a free block exists."""
    bk = (x >> 2) + nbx * ((y >> 2) + nby * (z >> 2))
    b = bidx[bk]
    if b < 0:
        if meta[2] > 0:
            meta[2] -= 1
            b = fstack[meta[2]]
        else:
            b = meta[1]
            meta[1] += 1
        bidx[bk] = b
    o = (x & 3) + 4 * (y & 3) + 16 * (z & 3)
    lab[b, o] = -1
    fmask[b] |= np.uint64(1) << np.uint64(o)
    bcount[b] += 1
    meta[0] += 1


@njit(cache=True, inline="always")
def _gdel(x, y, z, nbx, nby, bidx, lab, fmask, bcount, fstack, meta):
    """Unmark the frontier voxel (x, y, z); an emptied block goes back to the free stack."""
    bk = (x >> 2) + nbx * ((y >> 2) + nby * (z >> 2))
    b = bidx[bk]
    o = (x & 3) + 4 * (y & 3) + 16 * (z & 3)
    lab[b, o] = NONE
    fmask[b] &= ~(np.uint64(1) << np.uint64(o))
    bcount[b] -= 1
    meta[0] -= 1
    if bcount[b] == 0:
        bidx[bk] = -1
        fstack[meta[2]] = b
        meta[2] += 1


@njit(cache=True, inline="always")
def _face_step(x, y, z, j):
    """Face neighbour ``j`` (0..5: +x, -x, +y, -y, +z, -z) of voxel (x, y, z)."""
    if j == 0:
        x += 1
    elif j == 1:
        x -= 1
    elif j == 2:
        y += 1
    elif j == 3:
        y -= 1
    elif j == 4:
        z += 1
    else:
        z -= 1
    return x, y, z


@njit(cache=True)
def grid_insert(lins, kmin, kmax, bidx, lab, fmask, bcount, fstack, meta):
    """Mark the voxels ``lins`` (linear keys, not yet in the grid) frontier voxels with label -1.

    The caller provides enough free blocks (one per distinct block of ``lins`` at most).
    """
    nx = kmax[0] - kmin[0] + 1
    ny = kmax[1] - kmin[1] + 1
    nbx = (nx + 3) >> 2
    nby = (ny + 3) >> 2
    for i in range(lins.shape[0]):
        q = lins[i]
        x = q % nx
        y = (q // nx) % ny
        z = q // (nx * ny)
        if _glab(x, y, z, nbx, nby, bidx, lab) == NONE:
            _gadd(x, y, z, nbx, nby, bidx, lab, fmask, bcount, fstack, meta)


@njit(cache=True)
def lin_to_keys(lins, kmin, kmax):
    """(n, 3) int64 global keys of the linear domain keys ``lins`` (n,)."""
    nx = kmax[0] - kmin[0] + 1
    ny = kmax[1] - kmin[1] + 1
    out = np.empty((lins.shape[0], 3), np.int64)
    for i in range(lins.shape[0]):
        q = lins[i]
        out[i, 0] = q % nx + kmin[0]
        out[i, 1] = (q // nx) % ny + kmin[1]
        out[i, 2] = q // (nx * ny) + kmin[2]
    return out


@njit(cache=True)
def grid_labels(lins, kmin, kmax, bidx, lab):
    """(n,) int64 labels of the voxels ``lins`` (``NONE`` = not a frontier voxel)."""
    nx = kmax[0] - kmin[0] + 1
    ny = kmax[1] - kmin[1] + 1
    nbx = (nx + 3) >> 2
    nby = (ny + 3) >> 2
    out = np.empty(lins.shape[0], np.int64)
    for i in range(lins.shape[0]):
        q = lins[i]
        out[i] = _glab(q % nx, (q // nx) % ny, q // (nx * ny), nbx, nby, bidx, lab)
    return out
@njit(cache=True, inline="always")
def _value(x, y, z, kmin, kmax, nb, tkeys, tvals, blocks, cache):
    # cache = [packed block key, block index] of the last lookup: neighbours mostly share a block
    if x < kmin[0] or x > kmax[0] or y < kmin[1] or y > kmax[1] or z < kmin[2] or z > kmax[2]:
        return UNKNOWN
    rx = x - kmin[0]
    ry = y - kmin[1]
    rz = z - kmin[2]
    bkey = (rx >> 3) + nb[0] * ((ry >> 3) + nb[1] * (rz >> 3))
    if bkey == cache[0]:
        blk = cache[1]
    else:
        blk = table_lookup(tkeys, tvals, bkey)
        cache[0] = bkey
        cache[1] = blk
    if blk < 0:
        return UNKNOWN
    return blocks[blk, (rx & 7) + 8 * (ry & 7) + 64 * (rz & 7)]

@njit(cache=True)
def frontier_test(keys, kmin, kmax, nb, tkeys, tvals, blocks):
    """(n,) bool frontier status of global keys (n, 3).

    Written as one loop with the block lookup inline: numba's calls to helpers
    that take arrays cost a reference-count round trip per array, which dominated.
    """
    n = keys.shape[0]
    out = np.zeros(n, np.bool_)
    k0, k1, k2 = kmin[0], kmin[1], kmin[2]
    K0, K1, K2 = kmax[0], kmax[1], kmax[2]
    nbx, nby = nb[0], nb[1]
    mask = tkeys.shape[0] - 1
    cached = np.int64(-2)
    blk = np.int64(-1)
    own_key = np.int64(-2)
    own_blk = np.int64(-1)
    for i in range(n):
        x0 = keys[i, 0]
        y0 = keys[i, 1]
        z0 = keys[i, 2]
        if x0 < k0 or x0 > K0 or y0 < k1 or y0 > K1 or z0 < k2 or z0 > K2:
            continue
        for j in range(7):
            # j = 0: the voxel itself; 1..6: its face neighbours
            x, y, z = (x0, y0, z0) if j == 0 else _face_step(x0, y0, z0, j - 1)
            if x < k0 or x > K0 or y < k1 or y > K1 or z < k2 or z > K2:
                continue  # outside Ω never counts as unknown
            rx = x - k0
            ry = y - k1
            rz = z - k2
            bkey = (rx >> 3) + nbx * ((ry >> 3) + nby * (rz >> 3))
            # two cached blocks: the voxel's own (7 of 8 neighbours share it) and the last other one
            if bkey == own_key:
                b = own_blk
            elif bkey == cached:
                b = blk
            else:
                cached = bkey
                h = np.uint64(bkey)
                h ^= h >> np.uint64(33)
                h *= np.uint64(0xFF51AFD7ED558CCD)
                h ^= h >> np.uint64(33)
                slot = np.int64(h & np.uint64(mask))
                blk = -1
                while True:
                    kk = tkeys[slot]
                    if kk == bkey:
                        blk = tvals[slot]
                        break
                    if kk == -1:
                        break
                    slot = (slot + 1) & mask
                b = blk
            v = UNKNOWN if b < 0 else blocks[b, (rx & 7) + 8 * (ry & 7) + 64 * (rz & 7)]
            if j == 0:
                own_key = bkey
                own_blk = b
                if v == UNKNOWN or v > 0:
                    break  # not free: not a frontier
            elif v == UNKNOWN:
                out[i] = True
                break
    return out



@njit(cache=True)
def frontier_delta(changed, first, kmin, kmax, nb, tkeys, tvals, blocks, bidx, lab, fmask, bcount, fstack, meta):
    """Update the label grid after the voxels ``changed[first:]`` (global keys (n, 3)) changed state.

    A changed voxel is re-tested. Its 6-neighbours can only *lose* frontier status
    (a known voxel never becomes unknown again, so they can only lose an unknown
    neighbour), so only those currently in the grid are re-tested.
    New frontier voxels get label -1. Returns ``(added_lin, removed_lin,
    removed_labels, n_tested, next)``; ``next < len(changed)`` means the label
    blocks ran out: grow them and call again from ``next`` (re-testing is idempotent).
    """
    n = changed.shape[0]
    m = n - first
    added = np.empty(m, np.int64)
    removed = np.empty(7 * m, np.int64)
    rlab = np.empty(7 * m, np.int64)
    na = 0
    nr = 0
    k0, k1, k2 = kmin[0], kmin[1], kmin[2]
    K0, K1, K2 = kmax[0], kmax[1], kmax[2]
    nx = K0 - k0 + 1
    ny = K1 - k1 + 1
    nbx = (nx + 3) >> 2
    nby = (ny + 3) >> 2
    cap = lab.shape[0]
    own = frontier_test(changed[first:], kmin, kmax, nb, tkeys, tvals, blocks)
    # neighbours currently in the grid, re-tested in one batch below
    cand = np.empty((6 * m, 3), np.int64)
    nc = 0
    stop = n
    for i in range(first, n):
        if cap - meta[1] + meta[2] < 1:
            stop = i  # the caller grows the label blocks and resumes here
            break
        x0 = changed[i, 0]
        y0 = changed[i, 1]
        z0 = changed[i, 2]
        if x0 < k0 or x0 > K0 or y0 < k1 or y0 > K1 or z0 < k2 or z0 > K2:
            continue
        rx = x0 - k0
        ry = y0 - k1
        rz = z0 - k2
        cur = _glab(rx, ry, rz, nbx, nby, bidx, lab)
        if own[i - first]:
            if cur == NONE:
                _gadd(rx, ry, rz, nbx, nby, bidx, lab, fmask, bcount, fstack, meta)
                added[na] = rx + nx * (ry + ny * rz)
                na += 1
        elif cur != NONE:
            _gdel(rx, ry, rz, nbx, nby, bidx, lab, fmask, bcount, fstack, meta)
            if cur >= 0:
                removed[nr] = rx + nx * (ry + ny * rz)
                rlab[nr] = cur
                nr += 1
        for j in range(6):
            x, y, z = _face_step(rx, ry, rz, j)
            if x < 0 or x > K0 - k0 or y < 0 or y > K1 - k1 or z < 0 or z > K2 - k2:
                continue
            if _glab(x, y, z, nbx, nby, bidx, lab) != NONE:
                cand[nc, 0] = x + k0
                cand[nc, 1] = y + k1
                cand[nc, 2] = z + k2
                nc += 1
    still = frontier_test(cand[:nc], kmin, kmax, nb, tkeys, tvals, blocks)
    for c in range(nc):
        if still[c]:
            continue
        x = cand[c, 0] - k0
        y = cand[c, 1] - k1
        z = cand[c, 2] - k2
        cur = _glab(x, y, z, nbx, nby, bidx, lab)
        if cur == NONE:
            continue  # listed twice
        _gdel(x, y, z, nbx, nby, bidx, lab, fmask, bcount, fstack, meta)
        if cur >= 0:
            removed[nr] = x + nx * (y + ny * z)
            rlab[nr] = cur
            nr += 1
    return added[:na], removed[:nr], rlab[:nr], (stop - first) + nc, stop


@njit(cache=True)
def neighbour_labels(lins, kmin, kmax, bidx, lab, cs):
    """Labels (>= 0, with repeats) of frontier voxels 26-adjacent to the voxels ``lins`` in the same cell.

    Cells are ``cs`` voxels wide on each axis (clusters never cross a cell boundary).
    """
    nx = kmax[0] - kmin[0] + 1
    ny = kmax[1] - kmin[1] + 1
    nz = kmax[2] - kmin[2] + 1
    nbx = (nx + 3) >> 2
    nby = (ny + 3) >> 2
    out = np.empty(26 * lins.shape[0], np.int64)
    m = 0
    for i in range(lins.shape[0]):
        lin = lins[i]
        x = lin % nx
        y = (lin // nx) % ny
        z = lin // (nx * ny)
        x_lo = (x // cs) * cs
        y_lo = (y // cs) * cs
        z_lo = (z // cs) * cs
        x_hi = min(x_lo + cs, nx) - 1
        y_hi = min(y_lo + cs, ny) - 1
        z_hi = min(z_lo + cs, nz) - 1
        for zz in range(max(z - 1, z_lo), min(z + 1, z_hi) + 1):
            for yy in range(max(y - 1, y_lo), min(y + 1, y_hi) + 1):
                for xx in range(max(x - 1, x_lo), min(x + 1, x_hi) + 1):
                    if xx == x and yy == y and zz == z:
                        continue
                    v = _glab(xx, yy, zz, nbx, nby, bidx, lab)
                    if v >= 0:
                        out[m] = v
                        m += 1
    return out[:m]


@njit(cache=True)
def relabel_components(seeds, kmin, kmax, bidx, lab, fmask, first_label, capacity, cs):
    """BFS over the label grid from ``seeds`` (linear keys), 26-connectivity within cells of ``cs`` voxels.

    Every reached voxel gets a new label ``first_label + c``. Returns
    ``(lins, offsets, old_labels)``: the reached keys grouped by component
    (``lins[offsets[c]:offsets[c + 1]]``) and the old labels met (with repeats).
    Seeds that are not frontier voxels or were reached already are skipped.
    A copy of ``fmask`` marks the voxels not reached yet: the 26 neighbour tests
    read 8 bytes a block, the labels are read and written once per reached voxel.
    """
    nx = kmax[0] - kmin[0] + 1
    ny = kmax[1] - kmin[1] + 1
    nz = kmax[2] - kmin[2] + 1
    nbx = (nx + 3) >> 2
    nby = (ny + 3) >> 2
    lins = np.empty(capacity, np.int64)
    # the queue keeps the coordinates too: no divisions in the inner loop
    qx = np.empty(capacity, np.int64)
    qy = np.empty(capacity, np.int64)
    qz = np.empty(capacity, np.int64)
    olds = np.empty(capacity, np.int64)
    offsets = np.empty(capacity + 1, np.int64)
    todo = fmask.copy()  # every frontier voxel carries a label < first_label here: all are still to reach
    one = np.uint64(1)
    n = 0
    nc = 0
    offsets[0] = 0
    for si in range(seeds.shape[0]):
        seed = seeds[si]
        sx = seed % nx
        sy = (seed // nx) % ny
        sz = seed // (nx * ny)
        sb = bidx[(sx >> 2) + nbx * ((sy >> 2) + nby * (sz >> 2))]
        if sb < 0:
            continue
        so = np.uint64((sx & 3) + 4 * (sy & 3) + 16 * (sz & 3))
        if not (todo[sb] >> so) & one:
            continue
        label = first_label + nc
        # the seed's cell, clipped to the domain: the BFS never leaves it
        x_lo = (sx // cs) * cs
        y_lo = (sy // cs) * cs
        z_lo = (sz // cs) * cs
        x_hi = min(x_lo + cs, nx) - 1
        y_hi = min(y_lo + cs, ny) - 1
        z_hi = min(z_lo + cs, nz) - 1
        todo[sb] &= ~(one << so)
        olds[n] = lab[sb, so]
        lab[sb, so] = label
        lins[n] = seed
        qx[n] = sx
        qy[n] = sy
        qz[n] = sz
        head = n
        n += 1
        while head < n:
            x = qx[head]
            y = qy[head]
            z = qz[head]
            head += 1
            for zz in range(max(z - 1, z_lo), min(z + 1, z_hi) + 1):
                for yy in range(max(y - 1, y_lo), min(y + 1, y_hi) + 1):
                    row = nbx * ((yy >> 2) + nby * (zz >> 2))
                    sub = 4 * (yy & 3) + 16 * (zz & 3)
                    for xx in range(max(x - 1, x_lo), min(x + 1, x_hi) + 1):
                        b = bidx[(xx >> 2) + row]
                        if b < 0:
                            continue
                        o = np.uint64((xx & 3) + sub)
                        if (todo[b] >> o) & one:
                            todo[b] &= ~(one << o)
                            olds[n] = lab[b, o]
                            lab[b, o] = label
                            lins[n] = xx + nx * (yy + ny * zz)
                            qx[n] = xx
                            qy[n] = yy
                            qz[n] = zz
                            n += 1
        nc += 1
        offsets[nc] = n
    return lins[:n], offsets[: nc + 1], olds[:n]


@njit(cache=True)
def unknown_neighbours(keys, kmin, kmax, nb, tkeys, tvals, blocks):
    """Unknown 6-neighbours inside the domain of keys (n, 3), as linear keys with repeats."""
    nx = kmax[0] - kmin[0] + 1
    ny = kmax[1] - kmin[1] + 1
    out = np.empty(6 * keys.shape[0], np.int64)
    m = 0
    cache = np.array([-2, -1], np.int64)
    for i in range(keys.shape[0]):
        for j in range(6):
            x, y, z = _face_step(keys[i, 0], keys[i, 1], keys[i, 2], j)
            if x < kmin[0] or x > kmax[0] or y < kmin[1] or y > kmax[1] or z < kmin[2] or z > kmax[2]:
                continue
            if _value(x, y, z, kmin, kmax, nb, tkeys, tvals, blocks, cache) == UNKNOWN:
                out[m] = (x - kmin[0]) + nx * ((y - kmin[1]) + ny * (z - kmin[2]))
                m += 1
    return out[:m]


@njit(cache=True, nogil=True)
def cluster_targets(keys, offsets, max_targets, kmin, kmax, nb, tkeys, tvals, blocks):
    """Gain targets of several clusters at once: their unknown 6-neighbours inside the domain.

    ``keys[offsets[c]:offsets[c + 1]]`` (global keys (n, 3)) are cluster c's voxels.
    Per cluster the distinct unknown neighbours are sorted by linear key and, when
    there are more than ``max_targets``, ``max_targets`` of them are picked evenly
    spread (``np.linspace(0, u - 1, max_targets).round()``). Returns ``(keys (t, 3),
    t_off (c + 1,))``: cluster c's targets are ``keys[t_off[c]:t_off[c + 1]]``.
    """
    nx = kmax[0] - kmin[0] + 1
    ny = kmax[1] - kmin[1] + 1
    nclu = offsets.shape[0] - 1
    t_off = np.zeros(nclu + 1, np.int64)
    biggest = 0
    for c in range(nclu):
        biggest = max(biggest, offsets[c + 1] - offsets[c])
    # one stream of unknown neighbours per direction: sorted when the voxels are (Frontier.keys are)
    buf = np.empty((6, biggest), np.int64)
    ns = np.zeros(6, np.int64)
    heads = np.zeros(6, np.int64)
    u = np.empty(6 * biggest, np.int64)
    out = np.empty((nclu * max_targets, 3), np.int64)
    m = 0
    cache = np.array([-2, -1], np.int64)
    for c in range(nclu):
        ns[:] = 0
        in_order = True
        prev = np.int64(-1)
        for i in range(offsets[c], offsets[c + 1]):
            x0 = keys[i, 0]
            y0 = keys[i, 1]
            z0 = keys[i, 2]
            lin0 = (x0 - kmin[0]) + nx * ((y0 - kmin[1]) + ny * (z0 - kmin[2]))
            if lin0 <= prev:
                in_order = False
            prev = lin0
            # the voxel's own block serves every neighbour inside it (most of them)
            own = -1
            if not (x0 < kmin[0] or x0 > kmax[0] or y0 < kmin[1] or y0 > kmax[1] or z0 < kmin[2] or z0 > kmax[2]):
                own = table_lookup(tkeys, tvals, ((x0 - kmin[0]) >> 3)
                                   + nb[0] * (((y0 - kmin[1]) >> 3) + nb[1] * ((z0 - kmin[2]) >> 3)))
            for j in range(6):
                x, y, z = _face_step(x0, y0, z0, j)
                if x < kmin[0] or x > kmax[0] or y < kmin[1] or y > kmax[1] or z < kmin[2] or z > kmax[2]:
                    continue
                rx = x - kmin[0]
                ry = y - kmin[1]
                rz = z - kmin[2]
                if own >= 0 and (rx >> 3) == ((x0 - kmin[0]) >> 3) and (ry >> 3) == ((y0 - kmin[1]) >> 3) \
                        and (rz >> 3) == ((z0 - kmin[2]) >> 3):
                    v = blocks[own, (rx & 7) + 8 * (ry & 7) + 64 * (rz & 7)]
                else:
                    v = _value(x, y, z, kmin, kmax, nb, tkeys, tvals, blocks, cache)
                if v == UNKNOWN:
                    buf[j, ns[j]] = rx + nx * (ry + ny * rz)
                    ns[j] += 1
        nu = 0
        if in_order:
            # six-way merge of sorted streams, dropping repeats: sorted distinct keys without a sort
            heads[:] = 0
            while True:
                bj = -1
                best = np.int64(0)
                for j in range(6):
                    if heads[j] < ns[j] and (bj < 0 or buf[j, heads[j]] < best):
                        best = buf[j, heads[j]]
                        bj = j
                if bj < 0:
                    break
                heads[bj] += 1
                if nu == 0 or best != u[nu - 1]:
                    u[nu] = best
                    nu += 1
        else:
            nb_ = 0
            for j in range(6):
                for i in range(ns[j]):
                    u[nb_] = buf[j, i]
                    nb_ += 1
            srt = np.sort(u[:nb_])
            for i in range(nb_):
                if i == 0 or srt[i] != srt[i - 1]:
                    u[nu] = srt[i]
                    nu += 1
        if nu <= max_targets:
            cnt = nu
        else:
            cnt = max_targets
        step = (nu - 1) / (max_targets - 1) if max_targets > 1 else 0.0
        for t in range(cnt):
            if nu <= max_targets:
                q = u[t]
            else:
                q = u[min(np.int64(np.round(t * step)), nu - 1)]
            out[m, 0] = q % nx + kmin[0]
            out[m, 1] = (q // nx) % ny + kmin[1]
            out[m, 2] = q // (nx * ny) + kmin[2]
            m += 1
        t_off[c + 1] = m
    return out[:m], t_off


@njit(cache=True, nogil=True)
def frustum_counts(cand, yaw, t_lo, t_hi, targets, R_bc, t_bc, intr, max_range):
    """(c,) int64 upper bound of :func:`~geoexplore.mapping.raycast.view_gains`: the targets in the frustum.

    The same range and projection tests as ``view_gains``, without the line of
    sight, and a hair more permissive (so rounding can never make it smaller).
    """
    nc = cand.shape[0]
    out = np.zeros(nc, np.int64)
    r2max = max_range * max_range * (1.0 + 1e-9) + 1e-12
    rwc = np.empty((3, 3))
    for i in range(nc):
        ox, oy, oz = camera_at(cand[i, 0], cand[i, 1], cand[i, 2], yaw[i], R_bc, t_bc, rwc)
        g = 0
        for j in range(t_lo[i], t_hi[i]):
            if in_view(targets[j, 0] - ox, targets[j, 1] - oy, targets[j, 2] - oz, rwc, r2max, 0.0, intr, 1e-6):
                g += 1
        out[i] = g
    return out


@njit(cache=True, inline="always")
def _is_clear(px, py, pz, offsets, lower_bounds, res, inv_res, kmin, kmax, nb, tkeys, tvals, blocks,
              unknown_is_obstacle, clearance):
    """``distance_kernel(point) >= clearance``, stopping at the first obstacle voxel closer than ``clearance``."""
    nbx = nb[0]
    nby = nb[1]
    half = 0.5 * res
    qx = np.int64(np.floor(np.float64(np.float32(px)) * inv_res))
    qy = np.int64(np.floor(np.float64(np.float32(py)) * inv_res))
    qz = np.int64(np.floor(np.float64(np.float32(pz)) * inv_res))
    cached = np.int64(-2)
    blk = np.int64(-1)
    for j in range(offsets.shape[0]):
        if lower_bounds[j] >= clearance:
            break
        x = qx + offsets[j, 0]
        y = qy + offsets[j, 1]
        z = qz + offsets[j, 2]
        if x < kmin[0] or x > kmax[0] or y < kmin[1] or y > kmax[1] or z < kmin[2] or z > kmax[2]:
            v = UNKNOWN
        else:
            rx = x - kmin[0]
            ry = y - kmin[1]
            rz = z - kmin[2]
            bkey = (rx >> 3) + nbx * ((ry >> 3) + nby * (rz >> 3))
            if bkey != cached:
                cached = bkey
                blk = table_lookup(tkeys, tvals, bkey)
            v = UNKNOWN if blk < 0 else blocks[blk, (rx & 7) + 8 * (ry & 7) + 64 * (rz & 7)]
        if v == UNKNOWN:
            if not unknown_is_obstacle:
                continue
        elif v <= 0:
            continue
        dx = max(abs(px - (x + 0.5) * res) - half, 0.0)
        dy = max(abs(py - (y + 0.5) * res) - half, 0.0)
        dz = max(abs(pz - (z + 0.5) * res) - half, 0.0)
        if np.sqrt(dx * dx + dy * dy + dz * dz) < clearance:
            return False
    return True


@njit(cache=True, inline="always")
def _gain_at_least(i, need, cand, yaw, t_lo, t_hi, targets, R_bc, t_bc, intr, max_range, res, inv_res, kmin, kmax,
                   nb, tkeys, tvals, blocks, bits, rwc, infr):
    """``view_gains`` of candidate i (the same tests, the same ray walk), or -1 once it cannot reach ``need``.

    Stopping early is what makes the branch and bound cheap: most candidates
    fall behind the k-th best gain after a fraction of their targets. With a
    free bit set (``bits``, empty for none) a line is first tried for a certain
    block near its target, then walked on the bits: the same answers, cheaper.
    """
    r2max = max_range * max_range
    k0, k1, k2 = kmin[0], kmin[1], kmin[2]
    R0, R1, R2 = kmax[0] - k0, kmax[1] - k1, kmax[2] - k2
    nbx, nby = nb[0], nb[1]
    hmask = tkeys.shape[0] - 1
    use_bits = bits.shape[0] > 0
    ox, oy, oz = camera_at(cand[i, 0], cand[i, 1], cand[i, 2], yaw[i], R_bc, t_bc, rwc)
    # first the frustum (cheap), then the walks: give up once the targets left in the frustum cannot reach need
    nf = 0
    for j in range(t_lo[i], t_hi[i]):
        if not in_view(targets[j, 0] - ox, targets[j, 1] - oy, targets[j, 2] - oz, rwc, r2max, 1e-9, intr, 0.0):
            continue
        infr[nf] = j
        nf += 1
    g = 0
    for jj in range(nf):
        if g + (nf - jj) < need:
            return -1
        j = infr[jj]
        tx, ty, tz = targets[j, 0], targets[j, 1], targets[j, 2]
        # line of sight through free voxels only, the target's own voxel excluded
        if use_bits:
            if sight_free_bits(ox, oy, oz, tx, ty, tz, res, inv_res, k0, k1, k2, R0, R1, R2, bits):
                g += 1
        elif line_of_sight_free(ox, oy, oz, tx, ty, tz, res, inv_res, k0, k1, k2, R0, R1, R2, nbx, nby, hmask,
                                tkeys, tvals, blocks):
            g += 1
    return g


@njit(cache=True, nogil=True)
def select_viewpoints(order, group_start, bound, cand, yaw, t_lo, t_hi, targets, R_bc, t_bc, intr, max_range, res,
                      kmin, kmax, nb, tkeys, tvals, blocks, bits, offsets, lower_bounds, unknown_is_obstacle, clearance,
                      k, min_gain):
    """Exact gains of the candidates that can reach a cluster's best ``k``, by branch and bound.

    ``order[group_start[g]:group_start[g + 1]]`` are cluster g's candidates by
    ``bound`` (an upper bound of the gain) descending. They are evaluated in that
    order, the clearance (``distance_kernel``) first, then the gain (the walk of
    ``view_gains``, given up once it cannot reach the k-th best gain so far), until
    ``k`` safe ones with gain >= ``min_gain`` are known and the k-th best gain
    exceeds the next bound: no candidate left can enter the best k.
    Returns (c,) int64 gains: exact for every candidate that can be among its
    cluster's best k, -1 for the others (not evaluated, unsafe, below ``min_gain``
    or behind the k best). ``bits``: the map's free bit set, or an empty array to
    walk the block hash.
    """
    gain = np.full(cand.shape[0], -1, np.int64)
    top = np.empty(k, np.int64)
    rwc = np.empty((3, 3))
    most = 0
    for i in range(t_lo.shape[0]):
        most = max(most, t_hi[i] - t_lo[i])
    infr = np.empty(most, np.int64)
    inv_res = 1.0 / res
    for g in range(group_start.shape[0] - 1):
        nt = 0
        for r in range(group_start[g], group_start[g + 1]):
            i = order[r]
            if nt == k and top[k - 1] > bound[i]:
                break
            if bound[i] < min_gain:
                break
            if clearance > 0.0 and not _is_clear(cand[i, 0], cand[i, 1], cand[i, 2], offsets, lower_bounds, res,
                                                  inv_res, kmin, kmax, nb, tkeys, tvals, blocks,
                                                  unknown_is_obstacle, clearance):
                continue
            # a tie with the k-th best can still win on distance or order: only a smaller gain is dropped
            need = top[k - 1] if nt == k else min_gain
            v = _gain_at_least(i, need, cand, yaw, t_lo, t_hi, targets, R_bc, t_bc, intr, max_range, res, inv_res,
                               kmin, kmax, nb, tkeys, tvals, blocks, bits, rwc, infr)
            if v < need:
                continue
            gain[i] = v
            # keep the k best gains found so far, descending
            if nt < k:
                top[nt] = v
                nt += 1
                p = nt - 1
            elif v > top[k - 1]:
                top[k - 1] = v
                p = k - 1
            else:
                continue
            while p > 0 and top[p - 1] < top[p]:
                top[p - 1], top[p] = top[p], top[p - 1]
                p -= 1
    return gain



@njit(cache=True)
def unknown_face_neighbours(keys, lo, hi, res, kmin, kmax, nb, tkeys, tvals, blocks, seen):
    """Distinct face neighbours of ``keys`` (global keys (n, 3)) that are unknown and inside ``(lo, hi)``.

    A neighbour counts when its centre ``(k + 0.5) * res`` lies strictly inside the
    box ``lo``..``hi`` (metres; Ω, which the domain ``kmin..kmax`` covers, so such a
    key is a domain key) and the map holds nothing for it (``UNKNOWN``). Filtering
    before the sort that orders them is what saves the time (most neighbours of a
    frontier voxel are known).

    Returns (m,) int64 codes ``(x - kmin0) * ny * nz + (y - kmin1) * nz + (z - kmin2)``,
    unsorted: ascending codes are keys in (x, y, z) order. ``seen`` is a zeroed
    (ceil(nx ny nz / 8),) uint8 bit set used to emit each neighbour once; pass an
    empty array to keep duplicates (a domain too large for a bit set) and make
    them unique afterwards.
    """
    n = keys.shape[0]
    out = np.empty(6 * n, np.int64)
    m = 0
    nbx = nb[0]
    nby = nb[1]
    ny = kmax[1] - kmin[1] + 1
    nz = kmax[2] - kmin[2] + 1
    dedupe = seen.shape[0] > 0
    cached = np.int64(-2)
    blk = np.int64(-1)
    for i in range(n):
        for d in range(6):
            x, y, z = _face_step(keys[i, 0], keys[i, 1], keys[i, 2], d)
            px = (np.float64(x) + 0.5) * res
            py = (np.float64(y) + 0.5) * res
            pz = (np.float64(z) + 0.5) * res
            if not (px > lo[0] and px < hi[0] and py > lo[1] and py < hi[1] and pz > lo[2] and pz < hi[2]):
                continue
            if x < kmin[0] or x > kmax[0] or y < kmin[1] or y > kmax[1] or z < kmin[2] or z > kmax[2]:
                continue  # cannot happen for a box inside the domain (kept for a caller's wider box)
            rx = x - kmin[0]
            ry = y - kmin[1]
            rz = z - kmin[2]
            bkey = (rx >> 3) + nbx * ((ry >> 3) + nby * (rz >> 3))
            if bkey != cached:
                cached = bkey
                blk = table_lookup(tkeys, tvals, bkey)
            if blk >= 0 and blocks[blk, (rx & 7) + 8 * (ry & 7) + 64 * (rz & 7)] != UNKNOWN:
                continue
            code = (rx * ny + ry) * nz + rz
            if dedupe:
                b = np.uint8(1 << (code & 7))
                if seen[code >> 3] & b:
                    continue
                seen[code >> 3] |= b
            out[m] = code
            m += 1
    return out[:m]
