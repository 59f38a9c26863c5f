"""OctoMap's binary OcTree format (``.bt``), so octovis and ROS's octomap tools open our maps.

Layout (OctoMap ``AbstractOcTree::writeBinary`` / ``OccupancyOcTreeBase::writeBinaryNode``):
a text header ``# Octomap OcTree binary file``, ``id OcTree``, ``size N`` (number of
tree nodes), ``res R``, ``data``, then the nodes depth-first from the root of a tree of
depth 16: each inner node writes two bytes with 2 bits per child (children 0-3 in
the first byte, 4-7 in the second, child i at bits 2i, 2i+1: ``01`` free leaf,
``10`` occupied leaf, ``11`` inner node, ``00`` unknown), then recurses into its
inner children in child order. Child index = x bit + 2 y bit + 4 z bit of the key at
that level. Like OctoMap's writer, the tree is written max-likelihood and pruned
(8 equal leaf children become one leaf).
"""

import numpy as np

from geoexplore.errors import InputFormatError, MappingError
from geoexplore.io.atomic import atomic_write_bytes

TREE_DEPTH = 16
KEY_OFFSET = 1 << 15
HEADER = "# Octomap OcTree binary file"

_FREE, _OCC, _INNER = 1, 2, 3


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Spread the 16 low bits of v so bit b lands at bit 3b (Morton interleave helper)."""
    x = v.astype(np.uint64) & np.uint64(0xFFFF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x0000FF0000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x00F00F00F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x0C30C30C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x249249249249)
    return x


def morton_codes(octo_keys: np.ndarray) -> np.ndarray:
    """(n,) uint64 codes whose 3-bit digits, from the top, are OctoMap's child indices."""
    k = np.asarray(octo_keys)
    return _spread_bits(k[:, 0]) | (_spread_bits(k[:, 1]) << np.uint64(1)) | (_spread_bits(k[:, 2]) << np.uint64(2))


def encode_tree(octo_keys: np.ndarray, occupied: np.ndarray) -> tuple[int, bytes]:
    """Node count and binary stream of the pruned max-likelihood octree of the given leaves.

    Parameters
    ----------
    octo_keys : (n, 3) integer
        OctoMap keys (0 .. 2^16 - 1) of the known finest voxels, unique.
    occupied : (n,) bool

    Returns
    -------
    (size, data) : the header's node count and the node stream.
    """
    if len(octo_keys) == 0:
        return 0, b""
    codes = morton_codes(octo_keys)
    order = np.argsort(codes, kind="stable")
    codes = codes[order]
    kinds = np.where(np.asarray(occupied)[order], _OCC, _FREE).astype(np.uint8)
    if codes.size > 1 and np.any(codes[1:] == codes[:-1]):
        raise MappingError("encode_tree: duplicate voxel keys")
    n_nodes = 0
    inner_codes, inner_levels, inner_enc = [], [], []
    three = np.uint64(3)
    for lvl in range(1, TREE_DEPTH + 1):
        parent = codes >> three
        child = (codes & np.uint64(7)).astype(np.int64)
        starts = np.flatnonzero(np.r_[True, parent[1:] != parent[:-1]])
        counts = np.diff(np.r_[starts, codes.size])
        gid = np.repeat(np.arange(starts.size), counts)
        # children of one parent are distinct, so their 2-bit fields do not overlap: a sum is an OR
        enc = np.add.reduceat(kinds.astype(np.uint32) << (2 * child).astype(np.uint32), starts)
        first_kind = kinds[starts]
        leaf = kinds != _INNER
        same = kinds == first_kind[gid]
        all_leaf = np.logical_and.reduceat(leaf & same, starts)
        # the root is never collapsed (a leaf root would not be written)
        prunable = (counts == 8) & all_leaf & (lvl < TREE_DEPTH)
        n_nodes += int(counts[~prunable].sum())
        keep_inner = ~prunable
        inner_codes.append(parent[starts][keep_inner])
        inner_levels.append(np.full(int(keep_inner.sum()), lvl, np.int64))
        inner_enc.append(enc[keep_inner])
        codes = parent[starts]
        kinds = np.where(prunable, first_kind, _INNER).astype(np.uint8)
    n_nodes += 1  # the root
    ic = np.concatenate(inner_codes)
    il = np.concatenate(inner_levels)
    ie = np.concatenate(inner_enc)
    # depth-first pre-order: by the node's position in the finest code space, parents first
    pos = ic << (three * il.astype(np.uint64))
    order = np.lexsort((-il, pos))
    ie = ie[order]
    data = np.empty(2 * ie.size, np.uint8)
    data[0::2] = (ie & 0xFF).astype(np.uint8)
    data[1::2] = ((ie >> 8) & 0xFF).astype(np.uint8)
    return n_nodes, data.tobytes()


def bt_bytes(resolution: float, octo_keys: np.ndarray, occupied: np.ndarray) -> bytes:
    """The whole ``.bt`` file for the given leaves."""
    size, data = encode_tree(octo_keys, occupied)
    header = (f"{HEADER}\n# (written by geoexplore)\n#\nid OcTree\nsize {size}\nres {float(resolution)!r}\n"
              "data\n")
    return header.encode("ascii") + data


def write_bt(path, occupancy_map) -> None:
    """Write an :class:`~geoexplore.mapping.occupancy.OccupancyMap` (or snapshot) as OctoMap ``.bt``.

    Raises
    ------
    MappingError
        The map's keys do not fit OctoMap's 16-bit key range (±2^15 voxels from 0).
    """
    keys, log_odds = occupancy_map.known_voxels()
    ok = keys + KEY_OFFSET
    if ok.size and (ok.min() < 0 or ok.max() >= 2 * KEY_OFFSET):
        raise MappingError(f"{path}: map extends beyond OctoMap's key range (±{KEY_OFFSET} voxels)")
    atomic_write_bytes(path, bt_bytes(occupancy_map.resolution, ok, log_odds > 0))


def read_bt_counts(path) -> tuple[int, int, float]:
    """Finest-voxel counts ``(n_occupied, n_free, resolution)`` of a ``.bt`` file (pure Python).

    Raises
    ------
    InputFormatError
        Not an OctoMap binary OcTree file, or its stream is truncated.
    """
    with open(path, "rb") as fh:
        raw = fh.read()
    first, _, rest = raw.partition(b"\n")
    if not first.decode("ascii", "replace").startswith(HEADER):
        raise InputFormatError(f"{path}: first line is not '{HEADER}'")
    size = res = None
    pos = len(first) + 1
    while True:
        nl = raw.find(b"\n", pos)
        if nl < 0:
            raise InputFormatError(f"{path}: header has no 'data' line")
        line = raw[pos:nl].decode("ascii", "replace").strip()
        pos = nl + 1
        if line.startswith("#") or not line:
            continue
        tok = line.split()
        if tok[0] == "id" and (len(tok) < 2 or tok[1] != "OcTree"):
            raise InputFormatError(f"{path}: tree id is {tok[1:]} , expected OcTree")
        if tok[0] == "size":
            size = int(tok[1])
        elif tok[0] == "res":
            res = float(tok[1])
        elif tok[0] == "data":
            break
    if size is None or res is None:
        raise InputFormatError(f"{path}: header lacks size or res")
    data = raw[pos:]
    n_occ = n_free = 0
    if size == 0:
        return 0, 0, res
    # iterative depth-first walk: (depth of the node whose 2 bytes come next)
    stack = [0]
    i = 0
    nodes = 1
    while stack:
        depth = stack.pop()
        if i + 2 > len(data):
            raise InputFormatError(f"{path}: node stream truncated at byte {i}")
        word = data[i] | (data[i + 1] << 8)
        i += 2
        leaf_voxels = 8 ** (TREE_DEPTH - depth - 1)
        inner = []
        for c in range(8):
            b = (word >> (2 * c)) & 3
            if b == 0:
                continue
            nodes += 1
            if b == 1:
                n_free += leaf_voxels
            elif b == 2:
                n_occ += leaf_voxels
            else:
                inner.append(depth + 1)
        stack.extend(reversed(inner))
    if nodes != size:
        raise InputFormatError(f"{path}: header says {size} nodes, stream has {nodes}")
    return n_occ, n_free, res


def octree_leaf_counts(tree, resolution: float) -> tuple[int, int]:
    """Finest-voxel (occupied, free) counts of an octomap-python ``OcTree``, to compare with ours.

    OctoMap prunes 8 equal children into one leaf, so a leaf of edge ``size`` stands for
    ``(size / resolution)^3`` finest voxels; :meth:`OccupancyMap.count_occupied` and
    ``count_free`` count finest voxels. The tree is used duck-typed (``begin_leafs``,
    ``getSize``, ``isNodeOccupied``): octomap-python is a test/benchmark peer, not a dependency.
    """
    occ = free = 0
    for leaf in tree.begin_leafs():
        n = int(round((leaf.getSize() / resolution) ** 3))
        if tree.isNodeOccupied(leaf):
            occ += n
        else:
            free += n
    return occ, free
