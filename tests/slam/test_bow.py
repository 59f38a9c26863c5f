"""Bag of words: vocabulary training, TF-IDF/L1 scores, database queries, and real EuRoC place recognition."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from geoexplore.errors import GeoexploreError, InputFormatError
from geoexplore.slam.bow import BowVector, KeyframeDatabase, Vocabulary, match_by_bow


def clustered_descriptors(rng, n_clusters=30, per_cluster=40, flips=8):
    """Descriptors scattered around random 256-bit centres (few bit flips each)."""
    centres = rng.integers(0, 2, (n_clusters, 256), dtype=np.uint8)
    bits = np.repeat(centres, per_cluster, axis=0)
    for row in bits:
        row[rng.choice(256, flips, replace=False)] ^= 1
    labels = np.repeat(np.arange(n_clusters), per_cluster)
    return np.packbits(bits, axis=1), labels


@pytest.fixture(scope="module")
def small_vocab():
    rng = np.random.default_rng(0)
    desc, labels = clustered_descriptors(rng)
    # "images": random subsets of clusters, so the idf varies between words
    images = []
    for _ in range(40):
        cl = rng.choice(30, 6, replace=False)
        images.append(desc[np.isin(labels, cl)])
    return Vocabulary.train(images, k=5, levels=3, rng=1), desc, labels


def test_training_separates_clusters(small_vocab):
    voc, desc, labels = small_vocab
    assert voc.n_words <= 5**3 and voc.node_desc.shape[1] == 32
    w = voc.words_of(desc)
    # descriptors of one cluster mostly share a word, and words rarely mix clusters
    purity = np.mean([np.bincount(labels[w == x]).max() / (w == x).sum() for x in np.unique(w)])
    assert purity > 0.9


def test_bow_scores(small_vocab):
    voc, desc, labels = small_vocab
    a, fa = voc.transform(desc[labels < 10])
    b, _ = voc.transform(desc[(labels >= 5) & (labels < 15)])
    c, _ = voc.transform(desc[labels >= 20])
    assert abs(a.weights.sum() - 1) < 1e-12 and np.all(np.diff(a.words) > 0)
    assert a.score(a) == pytest.approx(1.0)
    assert a.score(b) == pytest.approx(b.score(a))
    assert 1 > a.score(b) > a.score(c) >= 0
    assert BowVector(np.zeros(0, np.int32), np.zeros(0)).score(a) == 0.0
    # the feature vector partitions the features
    allf = np.sort(np.concatenate(fa.features))
    np.testing.assert_array_equal(allf, np.arange((labels < 10).sum()))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1), na=st.integers(1, 300), nb=st.integers(1, 300))
def test_l1_score_is_a_symmetric_similarity(small_vocab, seed, na, nb):
    voc, desc, _ = small_vocab
    rng = np.random.default_rng(seed)
    a, _ = voc.transform(desc[rng.choice(len(desc), na)])
    b, _ = voc.transform(desc[rng.choice(len(desc), nb)])
    s = a.score(b)
    assert 0.0 <= s <= 1.0 + 1e-12
    assert s == pytest.approx(b.score(a), abs=1e-12)
    if len(a):
        assert a.score(a) == pytest.approx(1.0)


def test_vocabulary_save_load_round_trip(small_vocab, tmp_path):
    voc, desc, _ = small_vocab
    path = tmp_path / "v.npz"
    voc.save(path)
    back = Vocabulary.load(path)
    np.testing.assert_array_equal(back.node_desc, voc.node_desc)
    np.testing.assert_array_equal(back.idf, voc.idf)
    np.testing.assert_array_equal(back.words_of(desc), voc.words_of(desc))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(InputFormatError, match="bad.npz"):
        Vocabulary.load(tmp_path / "bad.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(InputFormatError, match="not a geoexplore vocabulary"):
        Vocabulary.load(tmp_path / "other.npz")


def test_training_is_deterministic():
    rng = np.random.default_rng(3)
    desc, labels = clustered_descriptors(rng, 12, 20)
    imgs = [desc[labels == i] for i in range(12)]
    a = Vocabulary.train(imgs, k=4, levels=2, rng=7)
    b = Vocabulary.train(imgs, k=4, levels=2, rng=7)
    assert a.to_bytes() == b.to_bytes()
    with pytest.raises(GeoexploreError):
        Vocabulary.train(desc, k=4, levels=2)  # one array, not per-image arrays


def test_match_by_bow_matches_noisy_copies(small_vocab):
    voc, desc, labels = small_vocab
    rng = np.random.default_rng(4)
    sub = desc[::7]
    bits = np.unpackbits(sub, axis=1)
    for row in bits:
        row[rng.choice(256, 3, replace=False)] ^= 1
    noisy = np.packbits(bits, axis=1)
    _, f1 = voc.transform(sub)
    _, f2 = voc.transform(noisy)
    i1, i2 = match_by_bow(f1, sub, f2, noisy, max_dist=50, ratio=0.9)
    assert len(i1) > 0.3 * len(sub)
    assert np.mean(i1 == i2) > 0.95  # the copy is found, not another member of the cluster
    assert len(np.unique(i2)) == len(i2)
    # shared nodes but nothing within the Hamming threshold: no match, no error
    far = np.bitwise_not(sub)
    j1, j2 = match_by_bow(f1, sub, f1, far, max_dist=10)
    assert len(j1) == 0 and len(j2) == 0


def test_keyframe_database_query_and_erase(small_vocab):
    voc, desc, labels = small_vocab
    db = KeyframeDatabase(voc)
    bows = [voc.transform(desc[(labels >= 3 * i) & (labels < 3 * i + 6)])[0] for i in range(8)]
    for i, b in enumerate(bows):
        db.add(i, b)
    q = db.query(bows[3], exclude_ids=[3])
    assert q[0].kf_id in (2, 4) and all(c.kf_id != 3 for c in q)
    assert all(q[i].score >= q[i + 1].score for i in range(len(q) - 1))
    db.erase(2)
    db.erase(4)
    assert 2 not in db and len(db) == 6
    assert all(c.kf_id not in (2, 3, 4) for c in db.query(bows[3], exclude_ids=[3]))


def test_loop_candidates_use_covisibility_groups(small_vocab):
    voc, desc, labels = small_vocab
    db = KeyframeDatabase(voc)
    place_a = desc[labels < 6]
    place_b = desc[(labels >= 12) & (labels < 18)]
    rng = np.random.default_rng(5)
    # keyframes 0-2 see place A, 3-5 see place B, 6-7 (the recent ones) see place A again
    views = {}
    for i in range(8):
        src = place_a if i in (0, 1, 2, 6, 7) else place_b
        views[i] = voc.transform(src[rng.random(len(src)) < 0.7])[0]
        db.add(i, views[i])
    covis = {0: [1, 2], 1: [0, 2], 2: [1, 0], 3: [4, 5], 4: [3, 5], 5: [4, 3], 6: [7], 7: [6]}
    cands = db.detect_loop_candidates(7, views[7], connected_ids=[6], min_score=0.05,
                                      covisible=lambda k: covis[k])
    assert cands and set(cands) <= {0, 1, 2}
    reloc = db.detect_relocalization_candidates(views[4], covisible=lambda k: covis[k])
    assert reloc and set(reloc) <= {3, 4, 5}


# -------------------------------------------------------------------------------------------------
def test_shipped_vocabulary_loads():
    voc = Vocabulary.load()
    assert voc.k == 10 and voc.levels == 4 and voc.n_words > 5000
    assert np.all(voc.idf >= 0)


def euroc_loop_pairs(root):
    """Camera (with distortion), T_world_cam of the 4 frames, and the 4 grey images (see PROVENANCE.md there)."""
    import cv2
    import yaml

    from geoexplore.geometry import PinholeCamera, make_T, quat_xyzw_to_matrix

    d = root / "euroc_v101_loop_pairs"
    cfg = yaml.safe_load((d / "sensorLeft.yaml").read_text().replace("%YAML:1.0", ""))
    fu, fv, cu, cv = cfg["intrinsics"]
    k1, k2, p1, p2 = cfg["distortion_coefficients"]
    cam = PinholeCamera(752, 480, fu, fv, cu, cv, (k1, k2, p1, p2, 0.0))
    T_body_cam = np.array(cfg["T_BS"]["data"], dtype=float).reshape(4, 4)  # T_BS maps sensor -> body
    rows = np.loadtxt(d / "poses_world_T_body.csv", delimiter=",", comments="#")
    T_world_cam = []
    for r in rows:  # image_index, t_ns, px, py, pz, qw, qx, qy, qz
        qw, qx, qy, qz = r[5:9]
        T_world_cam.append(make_T(quat_xyzw_to_matrix([qx, qy, qz, qw]), r[2:5]) @ T_body_cam)
    images = [cv2.imread(str(d / f"left_img_{i}.png"), cv2.IMREAD_GRAYSCALE) for i in range(4)]
    return cam, T_world_cam, images


def test_euroc_loop_pair_is_recognised_with_its_rotation(shared_data):
    """Pair (0, 1) of V1_01 is a loop 98 s apart (37.5 deg): the database finds it, and matching plus the
    essential matrix of the undistorted keypoints gives its relative rotation within 3 deg."""
    import cv2

    from geoexplore.geometry import rotation_angle
    from geoexplore.slam.matching import match_masked
    from geoexplore.slam.orb import OrbExtractor

    cam, T_world_cam, images = euroc_loop_pairs(shared_data)
    ex = OrbExtractor(camera=cam)
    feats = [ex(im) for im in images]
    voc = Vocabulary.load()
    db = KeyframeDatabase(voc)
    bows = [voc.transform(f.descriptors)[0] for f in feats]
    for i in (1, 2, 3):  # pair (3, 2) is another place of the same room
        db.add(i, bows[i])
    best = db.query(bows[0])
    assert best[0].kf_id == 1
    assert best[0].score > 1.2 * best[1].score
    i0, i1, _ = match_masked(feats[0].descriptors, feats[1].descriptors, max_dist=50, ratio=0.8)
    u0, u1 = feats[0].uv_un[i0], feats[1].uv_un[i1]
    E, mask = cv2.findEssentialMat(u0, u1, cam.K, cv2.RANSAC, 0.999, 1.0)
    n_inl, R_10, _, _ = cv2.recoverPose(E, u0, u1, cam.K, mask=mask)
    R_gt = (np.linalg.inv(T_world_cam[1]) @ T_world_cam[0])[:3, :3]  # x_cam1 = R_10 x_cam0
    assert n_inl >= 50
    assert np.degrees(rotation_angle(R_gt)) == pytest.approx(37.5, abs=0.5)
    assert np.degrees(rotation_angle(R_10 @ R_gt.T)) < 3.0
