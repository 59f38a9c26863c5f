"""numba kernels for :mod:`geoexplore.mapping.frontiers`.

The frontier set is an open-addressing hash map from a voxel's linear domain key
``lin = rx + nx (ry + ny rz)`` (``r = k - kmin``) to its component label
(linear probing, ``EMPTY`` = -1, ``TOMB`` = -2 for deleted entries).
"""

import numpy as np
from numba import njit

from geoexplore.mapping.raycast import UNKNOWN, table_lookup

EMPTY = -1
TOMB = -2


@njit(cache=True, inline="always")
def _h(key, mask):
    h = np.uint64(key)
    h ^= h >> np.uint64(33)
    h *= np.uint64(0xC4CEB9FE1A85EC53)
    h ^= h >> np.uint64(33)
    return np.int64(h & np.uint64(mask))


@njit(cache=True, inline="always")
def hs_find(hk, key):
    """Slot of ``key`` or -1."""
    mask = hk.shape[0] - 1
    i = _h(key, mask)
    while True:
        k = hk[i]
        if k == key:
            return i
        if k == EMPTY:
            return -1
        i = (i + 1) & mask


@njit(cache=True, inline="always")
def hs_insert(hk, hv, key, value, counts):
    """Insert or overwrite; ``counts`` = [n_live, n_tomb] updated."""
    mask = hk.shape[0] - 1
    i = _h(key, mask)
    first_tomb = -1
    while True:
        k = hk[i]
        if k == key:
            hv[i] = value
            return
        if k == TOMB and first_tomb < 0:
            first_tomb = i
        if k == EMPTY:
            if first_tomb >= 0:
                i = first_tomb
                counts[1] -= 1
            hk[i] = key
            hv[i] = value
            counts[0] += 1
            return
        i = (i + 1) & mask


@njit(cache=True)
def hs_insert_many(hk, hv, keys, counts):
    """Insert ``keys`` with label -1."""
    for i in range(keys.shape[0]):
        hs_insert(hk, hv, keys[i], -1, counts)


@njit(cache=True)
def hs_rebuild(hk, hv, nk, nv):
    """Copy the live entries of (hk, hv) into the empty table (nk, nv); returns the live count."""
    counts = np.zeros(2, np.int64)
    for i in range(hk.shape[0]):
        if hk[i] >= 0:
            hs_insert(nk, nv, hk[i], hv[i], counts)
    return counts[0]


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


@njit(cache=True, inline="always")
def _set_status(lin, is_front, hk, hv, counts, added, removed, rlab, nn):
    """Make the table agree with ``is_front`` for ``lin``; nn = [n_added, n_removed]."""
    slot = hs_find(hk, lin)
    if is_front and slot < 0:
        hs_insert(hk, hv, lin, -1, counts)
        added[nn[0]] = lin
        nn[0] += 1
    elif (not is_front) and slot >= 0:
        lab = hv[slot]
        hk[slot] = TOMB
        counts[0] -= 1
        counts[1] += 1
        if lab >= 0:
            removed[nn[1]] = lin
            rlab[nn[1]] = lab
            nn[1] += 1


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
    for i in range(n):
        x0 = keys[i, 0]
        y0 = keys[i, 1]
        z0 = keys[i, 2]
        if x0 < k0 or x0 > K0 or y0 < k1 or y0 > K1 or z0 < k2 or z0 > K2:
            continue
        for j in range(7):
            x = x0
            y = y0
            z = z0
            if j == 1:
                x += 1
            elif j == 2:
                x -= 1
            elif j == 3:
                y += 1
            elif j == 4:
                y -= 1
            elif j == 5:
                z += 1
            elif j == 6:
                z -= 1
            if x < k0 or x > K0 or y < k1 or y > K1 or z < k2 or z > K2:
                continue  # outside Ω never counts as unknown
            rx = x - k0
            ry = y - k1
            rz = z - k2
            bkey = (rx >> 3) + nbx * ((ry >> 3) + nby * (rz >> 3))
            if bkey != cached:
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
            v = UNKNOWN if blk < 0 else blocks[blk, (rx & 7) + 8 * (ry & 7) + 64 * (rz & 7)]
            if j == 0:
                if v == UNKNOWN or v > 0:
                    break  # not free: not a frontier
            elif v == UNKNOWN:
                out[i] = True
                break
    return out


@njit(cache=True)
def frontier_delta(changed, first, kmin, kmax, nb, tkeys, tvals, blocks, hk, hv, counts):
    """Update the frontier hash map after the voxels ``changed[first:]`` changed state.

    A changed voxel is re-tested. Its 6-neighbours can only *lose* frontier status
    (a known voxel never becomes unknown again, so they can only lose an unknown
    neighbour), so only those currently in the table are re-tested.
    New frontier voxels get label -1. Returns ``(added_lin, removed_lin,
    removed_labels, n_tested, next)``; ``next < len(changed)`` means the table is
    half full: grow it and call again from ``next`` (re-testing is idempotent).
    """
    n = changed.shape[0]
    m = n - first
    added = np.empty(m, np.int64)
    removed = np.empty(7 * m, np.int64)
    rlab = np.empty(7 * m, np.int64)
    nn = np.zeros(2, np.int64)
    k0, k1, k2 = kmin[0], kmin[1], kmin[2]
    K0, K1, K2 = kmax[0], kmax[1], kmax[2]
    nx = K0 - k0 + 1
    ny = K1 - k1 + 1
    half = hk.shape[0] // 2
    hmask = hk.shape[0] - 1
    own = frontier_test(changed[first:], kmin, kmax, nb, tkeys, tvals, blocks)
    # neighbours currently in the table, re-tested in one batch below
    cand = np.empty((6 * m, 3), np.int64)
    nc = 0
    stop = n
    for i in range(first, n):
        if counts[0] + counts[1] + 1 > half:
            stop = i  # the caller grows the table and resumes here
            break
        x0 = changed[i, 0]
        y0 = changed[i, 1]
        z0 = changed[i, 2]
        if x0 < k0 or x0 > K0 or y0 < k1 or y0 > K1 or z0 < k2 or z0 > K2:
            continue
        q = (x0 - k0) + nx * ((y0 - k1) + ny * (z0 - k2))
        hh = np.uint64(q)
        hh ^= hh >> np.uint64(33)
        hh *= np.uint64(0xC4CEB9FE1A85EC53)
        hh ^= hh >> np.uint64(33)
        pos = np.int64(hh & np.uint64(hmask))
        present = False
        while True:
            kk = hk[pos]
            if kk == q:
                present = True
                break
            if kk == EMPTY:
                break
            pos = (pos + 1) & hmask
        if present != own[i - first]:  # the common case (no change) stays free of helper calls
            _set_status(q, own[i - first], hk, hv, counts, added, removed, rlab, nn)
        for j in range(6):
            x = x0
            y = y0
            z = z0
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
            if x < k0 or x > K0 or y < k1 or y > K1 or z < k2 or z > K2:
                continue
            # hs_find written out (helper calls taking arrays cost a refcount round trip)
            q = (x - k0) + nx * ((y - k1) + ny * (z - k2))
            hh = np.uint64(q)
            hh ^= hh >> np.uint64(33)
            hh *= np.uint64(0xC4CEB9FE1A85EC53)
            hh ^= hh >> np.uint64(33)
            pos = np.int64(hh & np.uint64(hmask))
            present = False
            while True:
                kk = hk[pos]
                if kk == q:
                    present = True
                    break
                if kk == EMPTY:
                    break
                pos = (pos + 1) & hmask
            if present:
                cand[nc, 0] = x
                cand[nc, 1] = y
                cand[nc, 2] = z
                nc += 1
    still = frontier_test(cand[:nc], kmin, kmax, nb, tkeys, tvals, blocks)
    for c in range(nc):
        if not still[c]:
            _set_status((cand[c, 0] - k0) + nx * ((cand[c, 1] - k1) + ny * (cand[c, 2] - k2)), False, hk, hv,
                        counts, added, removed, rlab, nn)
    return added[:nn[0]], removed[:nn[1]], rlab[:nn[1]], (stop - first) + nc, stop


@njit(cache=True)
def neighbour_labels(lins, kmin, kmax, hk, hv, cs):
    """Labels (≥ 0, with repeats) of frontier voxels 26-adjacent to the voxels ``lins`` in the same cell.

    Cells are ``cs`` voxels wide on each axis (clusters never cross a cell boundary).
    """
    nx = kmax[0] - kmin[0] + 1
    ny = kmax[1] - kmin[1] + 1
    nz = kmax[2] - kmin[2] + 1
    out = np.empty(26 * lins.shape[0], np.int64)
    m = 0
    for i in range(lins.shape[0]):
        lin = lins[i]
        x = lin % nx
        y = (lin // nx) % ny
        z = lin // (nx * ny)
        cx = x // cs
        cy = y // cs
        cz = z // cs
        for dz in range(-1, 2):
            zz = z + dz
            if zz < 0 or zz >= nz or zz // cs != cz:
                continue
            for dy in range(-1, 2):
                yy = y + dy
                if yy < 0 or yy >= ny or yy // cs != cy:
                    continue
                for dx in range(-1, 2):
                    xx = x + dx
                    if xx < 0 or xx >= nx or xx // cs != cx or (dx == 0 and dy == 0 and dz == 0):
                        continue
                    q = xx + nx * (yy + ny * zz)
                    s2 = -1
                    hmask = hk.shape[0] - 1
                    hh = np.uint64(q)
                    hh ^= hh >> np.uint64(33)
                    hh *= np.uint64(0xC4CEB9FE1A85EC53)
                    hh ^= hh >> np.uint64(33)
                    pos = np.int64(hh & np.uint64(hmask))
                    while True:
                        kk = hk[pos]
                        if kk == q:
                            s2 = pos
                            break
                        if kk == EMPTY:
                            break
                        pos = (pos + 1) & hmask
                    if s2 >= 0 and hv[s2] >= 0:
                        out[m] = hv[s2]
                        m += 1
    return out[:m]


@njit(cache=True)
def relabel_components(seeds, kmin, kmax, hk, hv, first_label, capacity, cs):
    """BFS over the frontier hash map from ``seeds`` (linear keys), 26-connectivity within cells of ``cs`` voxels.

    Every reached voxel gets a new label ``first_label + c``. Returns
    ``(lins, offsets, old_labels)``: the reached keys grouped by component
    (``lins[offsets[c]:offsets[c + 1]]``) and the old labels met (with repeats).
    """
    nx = kmax[0] - kmin[0] + 1
    ny = kmax[1] - kmin[1] + 1
    nz = kmax[2] - kmin[2] + 1
    lins = np.empty(capacity, np.int64)
    olds = np.empty(capacity, np.int64)
    offsets = np.empty(capacity + 1, np.int64)
    n = 0
    nc = 0
    offsets[0] = 0
    for si in range(seeds.shape[0]):
        slot = hs_find(hk, seeds[si])
        if slot < 0 or hv[slot] >= first_label:
            continue
        label = first_label + nc
        seed = seeds[si]
        cx = (seed % nx) // cs
        cy = ((seed // nx) % ny) // cs
        cz = (seed // (nx * ny)) // cs
        olds[n] = hv[slot]
        hv[slot] = label
        lins[n] = seeds[si]
        head = n
        n += 1
        while head < n:
            lin = lins[head]
            head += 1
            x = lin % nx
            y = (lin // nx) % ny
            z = lin // (nx * ny)
            for dz in range(-1, 2):
                zz = z + dz
                if zz < 0 or zz >= nz or zz // cs != cz:
                    continue
                for dy in range(-1, 2):
                    yy = y + dy
                    if yy < 0 or yy >= ny or yy // cs != cy:
                        continue
                    for dx in range(-1, 2):
                        xx = x + dx
                        if xx < 0 or xx >= nx or xx // cs != cx:
                            continue
                        q = xx + nx * (yy + ny * zz)
                        # hs_find, written out: helper calls with arrays cost a refcount round trip
                        s2 = -1
                        hmask = hk.shape[0] - 1
                        hh = np.uint64(q)
                        hh ^= hh >> np.uint64(33)
                        hh *= np.uint64(0xC4CEB9FE1A85EC53)
                        hh ^= hh >> np.uint64(33)
                        pos = np.int64(hh & np.uint64(hmask))
                        while True:
                            kk = hk[pos]
                            if kk == q:
                                s2 = pos
                                break
                            if kk == EMPTY:
                                break
                            pos = (pos + 1) & hmask
                        if s2 >= 0 and hv[s2] < first_label:
                            olds[n] = hv[s2]
                            hv[s2] = label
                            lins[n] = q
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
            x = keys[i, 0]
            y = keys[i, 1]
            z = keys[i, 2]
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
            if x < kmin[0] or x > kmax[0] or y < kmin[1] or y > kmax[1] or z < kmin[2] or z > kmax[2]:
                continue
            if _value(x, y, z, kmin, kmax, nb, tkeys, tvals, blocks, cache) == UNKNOWN:
                out[m] = (x - kmin[0]) + nx * ((y - kmin[1]) + ny * (z - kmin[2]))
                m += 1
    return out[:m]
