"""Bag of binary words for place recognition (after DBoW2, Gálvez-López & Tardós 2012).

A :class:`Vocabulary` is a tree with branching ``k`` and depth ``L`` whose nodes
are 256-bit ORB descriptors, trained by hierarchical k-majority clustering
(k-medians in Hamming space: the centre of a cluster is the bitwise majority of
its members, seeded by k-means++). Its leaves are the words; each word has an
inverse document frequency ``idf = log(N / n_w)`` over the training images.

An image's :class:`BowVector` holds the TF-IDF weights of its words normalised
to unit L1 norm, and two vectors score ``s = 1 - 0.5 |v - w|_1`` in [0, 1]
(DBoW2's L1 score). Its feature vector groups the image's features by their
ancestor node at a fixed depth, so guided matching (:func:`match_by_bow`) only
compares descriptors that fell into the same node, as ORB-SLAM's SearchByBoW.

The :class:`KeyframeDatabase` is the inverted file (word -> keyframes) with
ORB-SLAM's loop- and relocalisation-candidate selection (``KeyFrameDatabase.cc``).

File format (``.npz``, written by :meth:`Vocabulary.save`): ``format`` =
"geoexplore-bow", ``version`` = 1, ``k``, ``levels``, ``node_desc`` (N, 32) uint8,
``node_children`` (N, k) int32 (-1: none), ``node_depth`` (N,) int16,
``node_word`` (N,) int32 (-1: internal node), ``idf`` (W,) float64; node 0 is the root.
"""

from __future__ import annotations

import io
import logging
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geoexplore.errors import InputFormatError, SlamError

log = logging.getLogger(__name__)

FORMAT = "geoexplore-bow"
VERSION = 1
DEFAULT_VOCABULARY = Path(__file__).with_name("data") / "vocab_k10L4.npz"


def _as_desc(d, name="descriptors") -> np.ndarray:
    arr = np.ascontiguousarray(d, dtype=np.uint8) if np.asarray(d).size else np.zeros((0, 32), np.uint8)
    if arr.ndim != 2 or arr.shape[1] != 32:
        raise SlamError(f"{name} must be (n, 32) uint8 ORB descriptors, got {tuple(arr.shape)}")
    return arr


def _hamming_to_centres(d64: np.ndarray, c64: np.ndarray) -> np.ndarray:
    """(n, k) Hamming distances between (n, 4) and (k, 4) uint64 descriptor views."""
    return np.bitwise_count(d64[:, None, :] ^ c64[None, :, :]).sum(axis=-1, dtype=np.int32)


def _majority(bits: np.ndarray) -> np.ndarray:
    """Bitwise majority of (m, 256) 0/1 rows, packed to (32,) uint8 (ties -> 0, as DBoW2's FORB::meanValue)."""
    return np.packbits(bits.sum(axis=0) * 2 > len(bits))


def _kmajority(desc: np.ndarray, k: int, rng: np.random.Generator, max_iter: int = 20):
    """Cluster (n, 32) descriptors into k groups; returns (centres (k', 32), labels (n,))."""
    n = len(desc)
    d64 = desc.view(np.uint64)
    # k-means++ seeding (Arthur & Vassilvitskii 2007): pick far points with probability ∝ d²
    centres = [int(rng.integers(n))]
    dmin = _hamming_to_centres(d64, d64[centres[:1]])[:, 0].astype(np.float64)
    for _ in range(1, k):
        w = dmin**2
        if w.sum() <= 0:
            break  # all remaining points coincide with a centre
        c = int(rng.choice(n, p=w / w.sum()))
        centres.append(c)
        dmin = np.minimum(dmin, _hamming_to_centres(d64, d64[[c]])[:, 0])
    C = desc[centres].copy()
    bits = np.unpackbits(desc, axis=1)
    labels = np.full(n, -1)
    for _ in range(max_iter):
        new = np.argmin(_hamming_to_centres(d64, C.view(np.uint64)), axis=1)
        if np.array_equal(new, labels):
            break
        labels = new
        for c in range(len(C)):
            m = labels == c
            if m.any():
                C[c] = _majority(bits[m])
    # drop empty clusters (possible with duplicated descriptors)
    used = np.unique(labels)
    remap = np.full(len(C), -1)
    remap[used] = np.arange(len(used))
    return C[used], remap[labels]


@dataclass(frozen=True)
class BowVector:
    """Sparse L1-normalised TF-IDF word histogram of one image.

    Attributes
    ----------
    words : (m,) int32, sorted, unique
    weights : (m,) float64, sum 1 (empty when the image has no weighted word)
    """

    words: np.ndarray
    weights: np.ndarray

    def __len__(self) -> int:
        return int(len(self.words))

    def score(self, other: BowVector) -> float:
        """DBoW2's L1 score ``1 - 0.5 |v - w|_1`` in [0, 1] (1: identical)."""
        if len(self) == 0 or len(other) == 0:
            return 0.0
        _, ia, ib = np.intersect1d(self.words, other.words, assume_unique=True, return_indices=True)
        a, b = self.weights[ia], other.weights[ib]
        # |v - w|_1 = 2 - sum_common(|a| + |b| - |a - b|) for unit L1 vectors
        return float(0.5 * np.sum(a + b - np.abs(a - b)))


@dataclass(frozen=True)
class FeatureVector:
    """Features of one image grouped by their vocabulary node at a fixed depth.

    Attributes
    ----------
    nodes : (m,) int32, sorted node ids
    features : tuple of (c,) intp arrays, the feature indices under each node
    """

    nodes: np.ndarray
    features: tuple

    def as_dict(self) -> dict:
        return {int(n): f for n, f in zip(self.nodes, self.features)}


@dataclass(frozen=True)
class Vocabulary:
    """A trained k-ary vocabulary tree of binary words (see the module docstring for the file format)."""

    k: int
    levels: int
    node_desc: np.ndarray
    node_children: np.ndarray
    node_depth: np.ndarray
    node_word: np.ndarray
    idf: np.ndarray
    _word_node: np.ndarray = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        if self._word_node is None:
            wn = np.full(len(self.idf), -1, np.int64)
            leaf = np.flatnonzero(self.node_word >= 0)
            wn[self.node_word[leaf]] = leaf
            object.__setattr__(self, "_word_node", wn)

    @property
    def n_words(self) -> int:
        return int(len(self.idf))

    # -------------------------------------------------------------------------------------------
    @staticmethod
    def train(descriptors: Sequence[np.ndarray], k: int = 10, levels: int = 4,
              rng: np.random.Generator | int | None = 0, max_iter: int = 20,
              progress: Callable[[int, int], None] | None = None) -> Vocabulary:
        """Train a vocabulary by hierarchical k-majority clustering.

        Parameters
        ----------
        descriptors : sequence of (n_i, 32) uint8
            ORB descriptors, one array per training image (the images define the idf).
        k, levels : int
            Branching factor and depth; at most ``k ** levels`` words.
        rng : numpy Generator or seed
        max_iter : int
            Iterations of each k-majority clustering.
        progress : callable(done, total), optional
            Called after each level of the tree is built.

        Returns
        -------
        Vocabulary
        """
        if isinstance(descriptors, np.ndarray):
            raise SlamError("descriptors must be a sequence of per-image (n_i, 32) arrays, not one array")
        if k < 2 or levels < 1:
            raise SlamError(f"vocabulary needs k >= 2 and levels >= 1, got k={k}, levels={levels}")
        rng = np.random.default_rng(rng)
        per_image = [_as_desc(d, f"descriptors[{i}]") for i, d in enumerate(descriptors)]
        per_image = [d for d in per_image if len(d)]
        if not per_image:
            raise SlamError("no training descriptors")
        all_desc = np.concatenate(per_image)
        node_desc = [np.zeros(32, np.uint8)]
        node_depth = [0]
        children: list[list[int]] = [[]]
        # breadth-first: (node id, indices of its descriptors)
        frontier = [(0, np.arange(len(all_desc)))]
        for depth in range(1, levels + 1):
            nxt = []
            for node, idx in frontier:
                sub = all_desc[idx]
                if len(sub) <= k:  # too few to cluster: every distinct descriptor is its own child (DBoW2)
                    uniq, inv = np.unique(sub, axis=0, return_inverse=True)
                    C, labels = uniq, inv.ravel()
                else:
                    C, labels = _kmajority(sub, k, rng, max_iter)
                for c in range(len(C)):
                    cid = len(node_desc)
                    node_desc.append(C[c])
                    node_depth.append(depth)
                    children.append([])
                    children[node].append(cid)
                    nxt.append((cid, idx[labels == c]))
            if progress is not None:
                progress(depth, levels)
            frontier = [f for f in nxt if len(f[1]) > 1]
            if not frontier:
                break
        N = len(node_desc)
        ch = np.full((N, k), -1, np.int32)
        for i, c in enumerate(children):
            ch[i, : len(c)] = c
        is_leaf = (ch < 0).all(axis=1)
        is_leaf[0] = False
        node_word = np.full(N, -1, np.int32)
        node_word[is_leaf] = np.arange(int(is_leaf.sum()), dtype=np.int32)
        voc = Vocabulary(k, levels, np.array(node_desc, np.uint8), ch, np.array(node_depth, np.int16), node_word,
                         np.zeros(int(is_leaf.sum())))
        # idf over the training images: log(N_images / images containing the word)
        counts = np.zeros(voc.n_words)
        for d in per_image:
            counts[np.unique(voc.words_of(d))] += 1
        idf = np.log(len(per_image) / np.maximum(counts, 1.0))
        return Vocabulary(k, levels, voc.node_desc, ch, voc.node_depth, node_word, idf)

    # -------------------------------------------------------------------------------------------
    def _descend(self, desc: np.ndarray, fv_depth: int):
        """(leaf, node at depth ``fv_depth``) of each descriptor: (n,) int64 node ids each."""
        from geoexplore.slam._kernels import bow_descend

        cur, at_depth = bow_descend(np.ascontiguousarray(desc).view(np.uint64),
                                    np.ascontiguousarray(self.node_desc).view(np.uint64),
                                    np.ascontiguousarray(self.node_children, np.int32), int(self.levels),
                                    int(fv_depth))
        if fv_depth > self.levels or fv_depth <= 0:
            at_depth = cur.copy()
        # branches that end above fv_depth keep their leaf as the node
        shallow = self.node_depth[cur] < fv_depth
        at_depth[shallow] = cur[shallow]
        return cur, at_depth

    def words_of(self, descriptors) -> np.ndarray:
        """(n,) word id of each descriptor."""
        desc = _as_desc(descriptors)
        if len(desc) == 0:
            return np.zeros(0, np.int32)
        leaf, _ = self._descend(desc, self.levels)
        return self.node_word[leaf]

    def transform(self, descriptors, fv_depth: int | None = None) -> tuple[BowVector, FeatureVector]:
        """Bag-of-words vector and feature vector of one image's descriptors.

        Parameters
        ----------
        descriptors : (n, 32) uint8
        fv_depth : int, optional
            Depth of the nodes that group features for guided matching (default
            ``levels // 2``, the analogue of ORB-SLAM's 4 levels up from the leaves of a 6-level tree).

        Returns
        -------
        BowVector, FeatureVector
        """
        desc = _as_desc(descriptors)
        fv_depth = max(1, self.levels // 2) if fv_depth is None else int(fv_depth)
        if len(desc) == 0:
            e = np.zeros(0, np.int32)
            return BowVector(e, np.zeros(0)), FeatureVector(e.copy(), ())
        leaf, grp = self._descend(desc, fv_depth)
        words = self.node_word[leaf]
        uw, cnt = np.unique(words, return_counts=True)
        w = cnt * self.idf[uw]  # TF-IDF; the tf's 1/n cancels in the L1 normalisation
        keep = w > 0
        uw, w = uw[keep], w[keep]
        s = w.sum()
        bow = BowVector(uw.astype(np.int32), w / s if s > 0 else w)
        order = np.argsort(grp, kind="stable")
        g = grp[order]
        starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
        feats = tuple(np.split(order.astype(np.intp), starts[1:]))
        return bow, FeatureVector(g[starts].astype(np.int32), feats)

    # -------------------------------------------------------------------------------------------
    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez_compressed(buf, format=np.array(FORMAT), version=np.array(VERSION), k=np.array(self.k),
                            levels=np.array(self.levels), node_desc=self.node_desc,
                            node_children=self.node_children, node_depth=self.node_depth,
                            node_word=self.node_word, idf=self.idf)
        return buf.getvalue()

    def save(self, path) -> None:
        """Write the vocabulary atomically as ``.npz`` (format in the module docstring)."""
        from geoexplore.io.atomic import atomic_write_bytes

        atomic_write_bytes(Path(path), self.to_bytes())

    @staticmethod
    def load(path=None) -> Vocabulary:
        """Read a vocabulary file; ``None`` loads the one shipped with geoexplore."""
        from geoexplore.io.npz_files import read_versioned_npz

        path = Path(DEFAULT_VOCABULARY if path is None else path)
        z = read_versioned_npz(path, FORMAT, VERSION, "vocabulary",
                               ("k", "levels", "node_desc", "node_children", "node_depth", "node_word", "idf"))
        voc = Vocabulary(int(z["k"]), int(z["levels"]), z["node_desc"], z["node_children"], z["node_depth"],
                         z["node_word"], z["idf"])
        if voc.node_desc.shape[1:] != (32,) or voc.node_children.shape != (len(voc.node_desc), voc.k):
            raise InputFormatError(f"{path}: inconsistent vocabulary arrays")
        return voc


# ------------------------------------------------------------------------------------------------
def match_by_bow(fv1: FeatureVector, desc1, fv2: FeatureVector, desc2, max_dist: int = 50, ratio: float = 0.75,
                 valid1=None, valid2=None):
    """Guided matching inside shared vocabulary nodes (ORB-SLAM's ``SearchByBoW``).

    Parameters
    ----------
    fv1, fv2 : FeatureVector
    desc1, desc2 : (n1, 32), (n2, 32) uint8
    max_dist : int
        Hamming threshold (ORB-SLAM TH_LOW = 50).
    ratio : float
        Best / second-best ratio (0.75 for loops and relocalisation).
    valid1, valid2 : (n1,), (n2,) bool, optional
        Only these features take part (e.g. those with a map point).

    Returns
    -------
    i1, i2 : (m,) intp
        Matches, unique on both sides.
    """
    from geoexplore.slam.matching import hamming_matrix

    desc1, desc2 = _as_desc(desc1, "desc1"), _as_desc(desc2, "desc2")
    common, a, b = np.intersect1d(fv1.nodes, fv2.nodes, assume_unique=True, return_indices=True)
    q, t, dd = [], [], []
    for ia, ib in zip(a, b):
        f1, f2 = fv1.features[ia], fv2.features[ib]
        if valid1 is not None:
            f1 = f1[np.asarray(valid1)[f1]]
        if valid2 is not None:
            f2 = f2[np.asarray(valid2)[f2]]
        if len(f1) == 0 or len(f2) == 0:
            continue
        D = hamming_matrix(desc1[f1], desc2[f2])
        best = np.argmin(D, axis=1)
        bd = D[np.arange(len(f1)), best]
        if D.shape[1] > 1:
            part = np.partition(D, 1, axis=1)
            second = part[:, 1]
        else:
            second = np.full(len(f1), np.iinfo(np.int64).max)
        ok = (bd <= max_dist) & (bd < ratio * second)
        q.append(f1[ok])
        t.append(f2[best[ok]])
        dd.append(bd[ok])
    e = np.zeros(0, np.intp)
    if not q:
        return e, e.copy()
    q, t, dd = np.concatenate(q), np.concatenate(t), np.concatenate(dd)
    if len(q) == 0:
        return e, e.copy()
    # one match per target: the closest wins
    order = np.lexsort((dd, t))
    first = np.r_[True, t[order][1:] != t[order][:-1]]
    keep = np.sort(order[first])
    return q[keep].astype(np.intp), t[keep].astype(np.intp)


# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Candidate:
    """A database hit: keyframe id, its BoW score against the query, and words in common."""

    kf_id: int
    score: float
    common_words: int = 0


class KeyframeDatabase:
    """Inverted file word -> keyframes, with ORB-SLAM's candidate selection.

    The database holds only BoW vectors; covisibility comes from the caller's map
    as a callable ``covisible(kf_id) -> list[int]`` (best covisible first), so the
    database does not depend on the map module.
    """

    def __init__(self, vocabulary: Vocabulary):
        self.vocabulary = vocabulary
        self._inverted: dict[int, set[int]] = {}
        self._bows: dict[int, BowVector] = {}
        self._fvs: dict[int, FeatureVector] = {}

    def __len__(self) -> int:
        return len(self._bows)

    def __contains__(self, kf_id) -> bool:
        return int(kf_id) in self._bows

    def add(self, kf_id: int, bow: BowVector, fv: FeatureVector | None = None) -> None:
        """Index a keyframe's BoW vector (and keep its feature vector for guided matching)."""
        kf_id = int(kf_id)
        if kf_id in self._bows:
            self.erase(kf_id)
        self._bows[kf_id] = bow
        if fv is not None:
            self._fvs[kf_id] = fv
        for w in bow.words.tolist():
            self._inverted.setdefault(w, set()).add(kf_id)

    def add_descriptors(self, kf_id: int, descriptors) -> tuple[BowVector, FeatureVector]:
        """Transform a keyframe's descriptors with the vocabulary and index it; returns (bow, fv)."""
        bow, fv = self.vocabulary.transform(descriptors)
        self.add(kf_id, bow, fv)
        return bow, fv

    def erase(self, kf_id: int) -> None:
        kf_id = int(kf_id)
        bow = self._bows.pop(kf_id, None)
        self._fvs.pop(kf_id, None)
        if bow is None:
            return
        for w in bow.words.tolist():
            s = self._inverted.get(w)
            if s is not None:
                s.discard(kf_id)
                if not s:
                    del self._inverted[w]

    def clear(self) -> None:
        self._inverted.clear()
        self._bows.clear()
        self._fvs.clear()

    def ids(self) -> list[int]:
        return sorted(self._bows)

    def bow(self, kf_id: int) -> BowVector:
        return self._bows[int(kf_id)]

    def feature_vector(self, kf_id: int) -> FeatureVector | None:
        return self._fvs.get(int(kf_id))

    def _common_words(self, bow: BowVector, exclude: set[int]) -> dict[int, int]:
        common: dict[int, int] = {}
        for w in bow.words.tolist():
            for kf in self._inverted.get(w, ()):
                if kf not in exclude:
                    common[kf] = common.get(kf, 0) + 1
        return common

    def query(self, bow: BowVector, min_score: float = 0.0, exclude_ids: Iterable[int] = (),
              max_results: int | None = None) -> list[Candidate]:
        """Keyframes sharing words with ``bow`` and scoring at least ``min_score``, best first."""
        common = self._common_words(bow, {int(i) for i in exclude_ids})
        out = [Candidate(kf, self._bows[kf].score(bow), c) for kf, c in common.items()]
        out = [c for c in out if c.score >= min_score]
        out.sort(key=lambda c: (-c.score, c.kf_id))
        return out[:max_results] if max_results is not None else out

    def _accumulate(self, bow: BowVector, common: dict[int, int], min_score: float,
                    covisible: Callable[[int], Sequence[int]], words_frac: float = 0.8) -> list[int]:
        """ORB-SLAM's filtering: enough common words, score, then covisibility-accumulated score."""
        if not common:
            return []
        max_common = max(common.values())
        min_common = words_frac * max_common  # keyframes sharing at least 80 % of the best's words
        scores = {}
        for kf, c in common.items():
            if c > min_common:
                s = self._bows[kf].score(bow)
                if s >= min_score:
                    scores[kf] = s
        if not scores:
            return []
        # a place is a group: accumulate each candidate's score over its 10 best covisible neighbours
        acc, best_of = {}, {}
        for kf, s in scores.items():
            total, best, best_s = s, kf, s
            for nb in list(covisible(kf))[:10]:
                if nb in scores and common.get(nb, 0) > min_common:
                    total += scores[nb]
                    if scores[nb] > best_s:
                        best, best_s = nb, scores[nb]
            acc[kf] = total
            best_of[kf] = best
        best_acc = max(acc.values())
        keep = []
        for kf, a in sorted(acc.items(), key=lambda kv: (-kv[1], kv[0])):
            if a >= 0.75 * best_acc and best_of[kf] not in keep:  # groups within 75 % of the best
                keep.append(best_of[kf])
        return keep

    def detect_loop_candidates(self, kf_id: int, bow: BowVector, connected_ids: Iterable[int], min_score: float,
                               covisible: Callable[[int], Sequence[int]]) -> list[int]:
        """Loop candidates of keyframe ``kf_id`` (ORB-SLAM ``DetectLoopCandidates``).

        Parameters
        ----------
        kf_id : int
            The query keyframe (excluded).
        bow : BowVector
        connected_ids : iterable of int
            The query's covisible keyframes (excluded: they are not loops).
        min_score : float
            The lowest score between the query and its covisible keyframes.
        covisible : callable(kf_id) -> list[int]
            Best covisible keyframes of a keyframe, best first.

        Returns
        -------
        list[int]
            Candidate keyframe ids, best group first.
        """
        exclude = {int(i) for i in connected_ids} | {int(kf_id)}
        return self._accumulate(bow, self._common_words(bow, exclude), min_score, covisible)

    def detect_relocalization_candidates(self, bow: BowVector,
                                         covisible: Callable[[int], Sequence[int]]) -> list[int]:
        """Relocalisation candidates for a frame (ORB-SLAM ``DetectRelocalizationCandidates``)."""
        return self._accumulate(bow, self._common_words(bow, set()), 0.0, covisible)
