"""Map save/load: exact round trip of keyframes, features, points, observations and covisibility."""

import io

import numpy as np
import pytest

from geoexplore.errors import InputFormatError
from geoexplore.geometry import invert, make_T
from geoexplore.slam.map_io import database_for_map, load_map, map_to_bytes, save_map


def random_map(seed=0, nk=5, nf=120, n_pts=200):
    from geoexplore.slam.map import Map
    from geoexplore.slam.orb import OrbFeatures

    rng = np.random.default_rng(seed)
    m = Map()
    P = rng.uniform([-2, -2, 3], [2, 2, 6], (n_pts, 3))
    pid_of = {}
    for k in range(nk):
        uv = rng.uniform([0, 0], [640, 360], (nf, 2))
        f = OrbFeatures(uv, uv + rng.normal(size=(nf, 2)) * 0.1, rng.integers(0, 8, nf).astype(np.int32),
                        rng.uniform(0, 360, nf), rng.uniform(0, 100, nf),
                        rng.integers(0, 256, (nf, 32), dtype=np.uint8), 1.2)
        kf = m.add_keyframe(0.1 * k, invert(make_T(np.eye(3), [0.2 * k, 0, 0])), f)
        for i, j in enumerate(rng.choice(n_pts, nf // 2, replace=False).tolist()):
            if j in pid_of:
                m.add_observation(m.points[pid_of[j]], kf, i)
            else:
                pid_of[j] = m.add_point(P[j], kf, i).id
        for p in set(kf.point_ids[kf.point_ids >= 0].tolist()):
            m.update_point(m.points[p])
        m.update_connections(kf)
    m.erase_keyframe(m.keyframes[2])  # ids need not be contiguous
    return m


def assert_maps_equal(a, b):
    assert sorted(a.keyframes) == sorted(b.keyframes)
    assert sorted(a.points) == sorted(b.points)
    for k in a.keyframes:
        ka, kb = a.keyframes[k], b.keyframes[k]
        assert ka.timestamp == kb.timestamp
        np.testing.assert_array_equal(ka.T_cam_world, kb.T_cam_world)
        np.testing.assert_array_equal(ka.point_ids, kb.point_ids)
        for attr in ("uv", "uv_un", "levels", "angles", "responses", "descriptors"):
            np.testing.assert_array_equal(getattr(ka.features, attr), getattr(kb.features, attr))
        assert ka.connections == kb.connections
    for p in a.points:
        pa, pb = a.points[p], b.points[p]
        np.testing.assert_array_equal(pa.xyz, pb.xyz)
        np.testing.assert_array_equal(pa.descriptor, pb.descriptor)
        np.testing.assert_array_equal(pa.normal, pb.normal)
        assert pa.observations == pb.observations
        assert (pa.min_distance, pa.max_distance, pa.visible, pa.found, pa.first_kf, pa.ref_kf) == \
               (pb.min_distance, pb.max_distance, pb.visible, pb.found, pb.first_kf, pb.ref_kf)


def test_map_round_trip_is_exact(tmp_path):
    m = random_map()
    K = np.array([[400.0, 0, 320], [0, 400.0, 180], [0, 0, 1]])
    path = save_map(tmp_path / "map.npz", m, K, metadata={"sequence": "synthetic"})
    back, meta = load_map(path)
    assert_maps_equal(m, back)
    np.testing.assert_array_equal(meta["K"], K)
    assert meta["user"] == {"sequence": "synthetic"}
    # the round trip is a fixed point
    assert map_to_bytes(back, K, {"sequence": "synthetic"}) == map_to_bytes(m, K, {"sequence": "synthetic"})
    # new ids continue after the stored ones
    kf = back.add_keyframe(9.0, np.eye(4), m.keyframes[0].features)
    assert kf.id == max(m.keyframes) + 1


def test_empty_map_round_trip(tmp_path):
    from geoexplore.slam.map import Map

    back, meta = load_map(save_map(tmp_path / "e.npz", Map()))
    assert not back.keyframes and not back.points and meta["K"] is None


def test_bad_map_files_raise_naming_the_file(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"nope")
    with pytest.raises(InputFormatError, match="bad.npz"):
        load_map(bad)
    np.savez(tmp_path / "vocab.npz", format=np.array("geoexplore-bow"), version=np.array(1))
    with pytest.raises(InputFormatError, match="not a geoexplore map"):
        load_map(tmp_path / "vocab.npz")
    # a truncated feature table
    z = dict(np.load(io.BytesIO(map_to_bytes(random_map()))))
    z["feat_level"] = z["feat_level"][:-3]
    np.savez(tmp_path / "cut.npz", **z)
    with pytest.raises(InputFormatError, match="feat_level"):
        load_map(tmp_path / "cut.npz")
    z = dict(np.load(io.BytesIO(map_to_bytes(random_map()))))
    z["version"] = np.array(99)
    np.savez(tmp_path / "v99.npz", **z)
    with pytest.raises(InputFormatError, match="version 99"):
        load_map(tmp_path / "v99.npz")


def test_database_for_loaded_map(tmp_path):
    m = random_map(1)
    back, _ = load_map(save_map(tmp_path / "m.npz", m))
    db = database_for_map(back)
    assert db.ids() == sorted(back.keyframes)
    k = min(back.keyframes)
    assert db.query(db.bow(k))[0].kf_id == k
