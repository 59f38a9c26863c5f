"""Atlas: place recognition across maps, Sim(3) between them, merge, fusion and the essential graph.

Two maps of one synthetic scene (geoexplore.slam.synthetic) are built in different similarity frames,
as two monocular maps of the same place would be (each has its own origin and scale). The Atlas must
find the common place, recover the similarity, move the smaller map into the larger one's frame and
fuse the duplicated points.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from geoexplore.errors import SlamError
from geoexplore.geometry import Sim3
from geoexplore.slam import global_ba
from geoexplore.slam.atlas import Atlas, AtlasConfig, MergeResult, global_ba_problem, transform_pose, transform_records
from geoexplore.slam.config import LoopConfig
from geoexplore.slam.loop_closing import LoopCloser
from geoexplore.slam.map import Map
from geoexplore.slam.synthetic import make_scene, observe

S_B_WORLD = Sim3(0.5, Rotation.from_euler("zyx", [30, -10, 5], degrees=True).as_matrix(), np.array([1.0, 2.0, 0.5]))


@pytest.fixture(scope="module")
def vocabulary():
    from geoexplore.slam.bow import Vocabulary

    return Vocabulary.load()


def build_map(scene, views, S_map_world: Sim3, seed: int, point_noise: float = 0.0) -> tuple[Map, dict]:
    """Keyframes at ``views`` and every scene point seen by >= 2 of them, all in the frame ``S_map_world``.

    Returns the map and {point id: scene point index}.
    """
    rng = np.random.default_rng(seed)
    m = Map()
    seen: dict[int, list] = {}
    for v in views:
        f, idx = observe(scene, v, seed=seed * 100 + v)
        kf = m.add_keyframe(float(v), transform_pose(scene.T_cam_world(v), S_map_world), f)
        for i, p in enumerate(idx.tolist()):
            if p >= 0:
                seen.setdefault(p, []).append((kf, i))
    truth = {}
    for p, obs in sorted(seen.items()):
        if len(obs) < 2:
            continue
        X = scene.points_world[p] + rng.normal(0.0, point_noise, 3)
        mp = m.add_point(S_map_world.apply(X[None])[0], obs[0][0], obs[0][1])
        for kf, i in obs[1:]:
            m.add_observation(mp, kf, i)
        truth[mp.id] = p
    m.update_points(list(m.points))
    for kf in m.keyframes.values():
        m.update_connections(kf)
    return m, truth


def centre(T_cam_world):
    return -T_cam_world[:3, :3].T @ T_cam_world[:3, 3]


@pytest.fixture(scope="module")
def scene():
    return make_scene(n_points=1200, n_views=14, motion="sideways", step=0.15, depth=(2.0, 6.0), seed=3)


def _merge(scene, vocabulary, views_a, views_b, **cfg):
    a, truth_a = build_map(scene, views_a, Sim3.identity(), seed=1, point_noise=0.005)
    b, truth_b = build_map(scene, views_b, S_B_WORLD, seed=2, point_noise=0.005)
    n_a, n_b = len(a.points), len(b.points)
    atlas = Atlas(scene.camera.K, vocabulary, AtlasConfig(**cfg))
    atlas.add(a)
    kf = b.keyframes[min(b.keyframes)]  # the active map's first keyframe sees the retired map's last place
    cand = atlas.detect(kf, b)
    return a, b, truth_a, truth_b, n_a, n_b, atlas, cand


@pytest.mark.parametrize("views_b", [range(6, 12), range(6, 14)], ids=["active-smaller", "active-larger"])
def test_atlas_finds_the_common_place_and_merges(scene, vocabulary, views_b):
    a, b, truth_a, truth_b, n_a, n_b, atlas, cand = _merge(scene, vocabulary, range(0, 8), views_b, global_ba=False)
    assert cand, cand.reason
    assert cand.match_kf_id in (6, 7)  # the same place: views 6 and 7 are in both maps
    # S_active_other maps A's world (the scene frame) into B's: S_B_WORLD
    assert cand.S_active_other.s == pytest.approx(S_B_WORLD.s, rel=0.02)
    dR = cand.S_active_other.R.T @ S_B_WORLD.R
    assert np.degrees(Rotation.from_matrix(dR).magnitude()) < 0.5
    assert cand.n_matches >= 40

    res = atlas.merge(b, cand)
    assert res, res.reason
    assert len(atlas) == 0 and atlas.merges == 1
    active_smaller = len(views_b) < 8
    assert res.source_is_active == active_smaller
    merged = res.map
    assert merged is (a if active_smaller else b)
    assert len(merged.keyframes) == 8 + len(views_b)
    # the merged map is in the target's frame: scene frame for A, S_B_WORLD for B
    S_t = Sim3.identity() if active_smaller else S_B_WORLD
    err = [np.linalg.norm(centre(kf.T_cam_world) - S_t.apply(centre(scene.T_cam_world(int(kf.timestamp)))[None])[0])
           for kf in merged.keyframes.values()]
    assert max(err) < 0.02 * S_t.s
    # duplicated points are fused: the seam's points exist once
    assert res.n_fused >= 100
    assert len(merged.points) <= n_a + n_b - 100
    # every surviving point is near the scene point it stands for (a fused point: the target's)
    truth_t, truth_s = (truth_a, truth_b) if active_smaller else (truth_b, truth_a)
    src_of = {tp: sp for sp, tp in res.point_ids.items()}
    err = []
    for p, mp in merged.points.items():
        si = truth_t.get(p) if p not in src_of or p in truth_t else truth_s.get(src_of[p])
        if si is not None:
            err.append(np.linalg.norm(mp.xyz - S_t.apply(scene.points_world[si][None])[0]) / S_t.s)
    assert len(err) == len(merged.points)
    assert np.median(err) < 0.03
    # the two sides are connected in the covisibility graph
    assert res.seam_edges
    src_ids = set(res.kf_ids.values())
    assert any((i in src_ids) != (j in src_ids) for i, j in res.seam_edges)


def test_merge_fused_points_are_exact_duplicates(scene, vocabulary):
    a, b, truth_a, truth_b, n_a, n_b, atlas, cand = _merge(scene, vocabulary, range(0, 8), range(6, 12),
                                                           global_ba=True)
    res = atlas.merge(b, cand)
    assert res and res.source_is_active
    m = res.map
    # a fused point of B now is A's point of the same scene point (or one of them, when a keyframe saw both)
    same = 0
    checked = 0
    for pb, pt in res.point_ids.items():
        if pt in truth_a and pb in truth_b:
            checked += 1
            same += truth_a[pt] == truth_b[pb]
    assert checked >= 100 and same / checked > 0.95
    # positions after welding BA, essential graph and global BA: within a few cm of the truth (scene frame)
    ids = [p for p in m.points if p in truth_a]
    err = np.linalg.norm(np.array([m.points[p].xyz for p in ids]) - scene.points_world[[truth_a[p] for p in ids]],
                         axis=1)
    assert np.median(err) < 0.03
    assert "global_ba" in res.timings_ms and "pose_graph" in res.timings_ms


def test_merge_global_ba_left_to_the_caller_gives_the_same_map(scene, vocabulary):
    """``merge(..., global_ba=False)``, then :func:`global_ba_problem` solved apart: the inline merge, bit for bit."""
    merged = []
    for inline in (True, False):
        a, b, *_, atlas, cand = _merge(scene, vocabulary, range(0, 8), range(6, 12), global_ba=True)
        res = atlas.merge(b, cand, global_ba=None if inline else False)
        assert res and res.global_ba_due == (not inline) and res.gauge_kf == min(a.keyframes)
        assert ("global_ba" in res.timings_ms) == inline
        if not inline:
            problem = global_ba_problem(res.map, scene.camera.K, atlas.config, res.gauge_kf)
            assert problem.fixed_ids == (res.gauge_kf,)
            sol = global_ba.solve(problem)
            assert sol.ok
            global_ba.apply_solution(res.map, sol, parent_of=lambda k: None)
        merged.append(res.map)
    m_inline, m_later = merged
    assert list(m_inline.keyframes) == list(m_later.keyframes)
    for k in m_inline.keyframes:
        np.testing.assert_array_equal(m_inline.keyframes[k].T_cam_world, m_later.keyframes[k].T_cam_world)
    assert list(m_inline.points) == list(m_later.points)
    np.testing.assert_array_equal(np.array([p.xyz for p in m_inline.points.values()]),
                                  np.array([p.xyz for p in m_later.points.values()]))


def test_a_built_problem_is_refused_while_a_global_ba_is_in_flight(scene, vocabulary):
    a, *_ = build_map(scene, range(0, 6), Sim3.identity(), seed=1)
    lc = LoopCloser(a, scene.camera.K, LoopConfig(global_ba_lag_frames=40), vocabulary=vocabulary)
    lc.submit_global_ba(max(a.keyframes))
    assert lc.busy
    with pytest.raises(SlamError, match="in flight"):
        lc.submit_global_ba(max(a.keyframes), global_ba_problem(a, scene.camera.K, None, min(a.keyframes)))
    assert lc.sync() and not lc.busy
    lc.submit_global_ba(max(a.keyframes), global_ba_problem(a, scene.camera.K, None, min(a.keyframes)))
    assert lc.busy and lc.sync()


def test_no_merge_between_different_places(scene, vocabulary):
    other = make_scene(n_points=1200, n_views=6, motion="sideways", step=0.15, seed=11)
    a, _ = build_map(scene, range(0, 6), Sim3.identity(), seed=1)
    c, _ = build_map(other, range(0, 6), S_B_WORLD, seed=2)
    atlas = Atlas(scene.camera.K, vocabulary)
    atlas.add(a)
    cand = atlas.detect(c.keyframes[0], c)
    assert not cand and cand.reason
    assert not atlas.merge(c, cand)
    assert len(atlas) == 1 and len(a.keyframes) == 6  # nothing moved


def test_atlas_bad_input(scene, vocabulary):
    with pytest.raises(SlamError, match="K must be"):
        Atlas(np.eye(2), vocabulary)
    atlas = Atlas(scene.camera.K, vocabulary)
    with pytest.raises(SlamError, match="map_ must be"):
        atlas.add("not a map")
    m = Map()
    atlas.add(m)
    with pytest.raises(SlamError, match="already"):
        atlas.add(m)
    with pytest.raises(SlamError, match="index"):
        atlas.remove(5)
    with pytest.raises(SlamError, match=r"\(4, 4\)"):
        transform_pose(np.eye(3), Sim3.identity())
    with pytest.raises(SlamError, match="successful"):
        transform_records([], 0, 1, MergeResult(False, "x"))


def test_transform_records_renumbers_and_scales():
    res = MergeResult(True, "ok", S_target_source=Sim3(2.0, np.eye(3), np.zeros(3)), kf_ids={0: 10, 1: 11})
    rel = np.eye(4)
    rel[:3, 3] = [0.1, 0.2, 0.3]
    recs = [(0.0, "ok", 1, 0, rel), (0.1, "lost", 1, -1, None), (0.2, "ok", 0, 3, rel), (0.3, "ok", 1, 7, rel)]
    out = transform_records(recs, map_of_source=1, map_of_target=0, result=res)
    assert out[0][2:4] == (0, 10) and np.allclose(out[0][4][:3, 3], [0.2, 0.4, 0.6])
    assert out[1] == (0.1, "lost", 0, -1, None)
    assert out[2] is recs[2]
    assert out[3][3] == -1 and out[3][4] is None  # reference keyframe unknown to the merge: no pose


@settings(max_examples=40, deadline=None)
@given(s=st.floats(0.1, 10.0), angles=st.tuples(*[st.floats(-3.0, 3.0)] * 3),
       t=st.tuples(*[st.floats(-5.0, 5.0)] * 3), pose=st.tuples(*[st.floats(-3.0, 3.0)] * 6))
def test_transform_pose_keeps_the_image(s, angles, t, pose):
    """A point and a camera mapped by the same Sim(3) project to the same pixel (depth scales by s)."""
    S = Sim3(s, Rotation.from_rotvec(angles).as_matrix(), np.array(t))
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(pose[:3]).as_matrix()
    T[:3, 3] = pose[3:]
    X = np.array([[0.3, -0.2, 4.0], [1.0, 2.0, 3.0]])
    Xw = (X - T[:3, 3]) @ T[:3, :3]  # camera -> world
    T2 = transform_pose(T, S)
    pc = S.apply(Xw) @ T2[:3, :3].T + T2[:3, 3]
    assert np.allclose(pc, s * X, atol=1e-8 * max(1.0, s) * 10)
    assert np.allclose(T2[:3, :3] @ T2[:3, :3].T, np.eye(3), atol=1e-9)
