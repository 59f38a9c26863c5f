"""Two-view initialisation: synthetic accuracy, model selection, refusals, real TUM rotation."""

import numpy as np
import pytest

from geoexplore.geometry import quat_xyzw_to_matrix, rotation_angle
from geoexplore.slam.config import InitConfig, OrbConfig
from geoexplore.slam.initializer import reconstruct_two_view, triangulate
from geoexplore.slam.synthetic import make_scene, observe


def _pairs(scene, a=0, b=1, noise=0.5, seed=0):
    fa, ia = observe(scene, a, noise_px=noise, seed=seed)
    fb, ib = observe(scene, b, noise_px=noise, seed=seed + 1)
    common = np.intersect1d(ia, ib)
    ua = fa.uv_un[np.argsort(ia)][np.searchsorted(np.sort(ia), common)]
    ub = fb.uv_un[np.argsort(ib)][np.searchsorted(np.sort(ib), common)]
    return ua, ub, common


def test_triangulate_exact():
    rng = np.random.default_rng(0)
    X = rng.uniform([-1, -1, 2], [1, 1, 5], (50, 3))
    K = np.array([[400.0, 0, 320], [0, 400, 180], [0, 0, 1]])
    P1 = K @ np.c_[np.eye(3), np.zeros(3)]
    P2 = K @ np.c_[np.eye(3), [-0.3, 0, 0]]
    x1 = (X @ P1[:, :3].T + P1[:, 3])
    x2 = (X @ P2[:, :3].T + P2[:, 3])
    Y = triangulate(P1, P2, x1[:, :2] / x1[:, 2:], x2[:, :2] / x2[:, 2:])
    assert np.allclose(X, Y, atol=1e-8)


def test_general_scene_recovers_motion_with_F():
    scene = make_scene(1200, 2, "orbit", step=0.25, seed=1)
    ua, ub, common = _pairs(scene)
    res = reconstruct_two_view(ua, ub, scene.camera.K, InitConfig(), seed=0)
    assert res, res.reason
    assert res.model == "F"
    T_true = scene.T_cam_world(1) @ scene.poses[0]
    assert np.degrees(rotation_angle(res.T_c2_c1[:3, :3].T @ T_true[:3, :3])) < 0.5
    t_est = res.T_c2_c1[:3, 3] / np.linalg.norm(res.T_c2_c1[:3, 3])
    assert np.dot(t_est, T_true[:3, 3] / np.linalg.norm(T_true[:3, 3])) > 0.999
    assert res.n_good >= 50 and res.parallax_deg > 1.0
    # map scaled to median depth 1
    assert abs(np.median(res.points_c1[res.good, 2]) - 1.0) < 1e-9
    # structure up to scale
    s = np.median(scene.points_world[common[res.good], 2]) / np.median(res.points_c1[res.good, 2])
    truth = scene.points_world[common[res.good]]
    err = np.linalg.norm(res.points_c1[res.good] * s - truth, axis=1) / np.linalg.norm(truth, axis=1)
    assert np.median(err) < 0.03  # depth noise z^2 sigma / (f b) is ~2 % at 4 m with a 0.25 m baseline


def test_planar_scene_selects_homography():
    scene = make_scene(1200, 2, "sideways", step=0.3, depth=(4.0, 4.02), seed=2)
    ua, ub, _ = _pairs(scene, noise=0.3)
    res = reconstruct_two_view(ua, ub, scene.camera.K, InitConfig(), seed=0)
    assert res.rh > 0.4
    assert res.model == "H"
    if res:
        T_true = scene.T_cam_world(1) @ scene.poses[0]
        assert np.degrees(rotation_angle(res.T_c2_c1[:3, :3].T @ T_true[:3, :3])) < 1.0


@pytest.mark.parametrize("motion,step", [("static", 0.0), ("rotation", 0.05)])
def test_refuses_static_and_pure_rotation(motion, step):
    scene = make_scene(1200, 2, motion, step=step, seed=3)
    ua, ub, _ = _pairs(scene)
    res = reconstruct_two_view(ua, ub, scene.camera.K, InitConfig(), seed=0)
    assert not res
    assert res.reason


def test_too_few_matches_is_a_failure():
    res = reconstruct_two_view(np.zeros((10, 2)), np.ones((10, 2)), np.eye(3))
    assert not res and "matches" in res.reason


def test_seeded_result_is_reproducible():
    scene = make_scene(800, 2, "orbit", step=0.25, seed=4)
    ua, ub, _ = _pairs(scene, noise=1.0)
    a = reconstruct_two_view(ua, ub, scene.camera.K, seed=7)
    b = reconstruct_two_view(ua, ub, scene.camera.K, seed=7)
    assert np.array_equal(a.T_c2_c1, b.T_c2_c1) and np.array_equal(a.good, b.good)


def test_another_seed_draws_other_ransac_samples():
    """The seed reaches OpenCV's RANSACs (through the order of the matches): other seeds, other fits."""
    scene = make_scene(800, 2, "orbit", step=0.25, seed=4)
    ua, ub, _ = _pairs(scene, noise=1.0)
    T_true = scene.T_cam_world(1) @ scene.poses[0]
    fits = [reconstruct_two_view(ua, ub, scene.camera.K, seed=s) for s in range(3)]
    assert all(fits)
    assert len({r.T_c2_c1.tobytes() for r in fits}) > 1
    for r in fits:  # each is a good fit all the same (1 px noise)
        assert np.degrees(rotation_angle(r.T_c2_c1[:3, :3].T @ T_true[:3, :3])) < 1.0


def test_tum_consecutive_relative_rotation(shared_data):
    """Real fr3/office frames (~1 s apart): two-view rotation within 2 degrees of ground truth."""
    cv2 = pytest.importorskip("cv2")
    from geoexplore.slam.matching import match_masked, rotation_consistent
    from geoexplore.slam.orb import OrbExtractor

    d = shared_data / "tum_fr3_office_subset"
    gt = {}
    for line in (d / "groundtruth_at_frames_nearest20ms.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            v = line.split()
            gt[v[0]] = np.array(v[2:], float)
    rows = [ln.split() for ln in (d / "rgb.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    K = np.array([[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])
    ex = OrbExtractor(OrbConfig(n_features=2000))
    errs = []
    for (ta, fa), (tb, fb) in list(zip(rows, rows[1:]))[:10]:
        if ta not in gt or tb not in gt:
            continue
        f1, f2 = ex(cv2.imread(str(d / fa), 0)), ex(cv2.imread(str(d / fb), 0))
        i1, i2, _ = match_masked(f1.descriptors, f2.descriptors, None, max_dist=64, ratio=0.8)
        rc = rotation_consistent(f1.angles[i1], f2.angles[i2])
        res = reconstruct_two_view(f1.uv_un[i1[rc]], f2.uv_un[i2[rc]], K)
        R_true = quat_xyzw_to_matrix(gt[tb][3:]).T @ quat_xyzw_to_matrix(gt[ta][3:])
        errs.append(np.degrees(rotation_angle(res.T_c2_c1[:3, :3].T @ R_true)) if res else np.inf)
    errs = np.array(errs)
    assert len(errs) >= 8
    assert np.median(errs) < 2.0
    assert np.mean(errs < 2.0) >= 0.7


DATA = __import__("pathlib").Path(__file__).resolve().parents[1] / "data" / "slam"


def test_essential_solver_assertion_does_not_escape():
    """A real matched pair on which OpenCV's 5-point RANSAC asserts (solvePoly) for every seed."""
    import cv2

    d = np.load(DATA / "essential_solvepoly.npz")
    cv2.setRNGSeed(0)
    try:
        cv2.findEssentialMat(d["uv1"], d["uv2"], d["K"], cv2.RANSAC, 0.999, 1.96, maxIters=1000)
        raised = False
    except cv2.error:
        raised = True
    res = reconstruct_two_view(d["uv1"], d["uv2"], d["K"], InitConfig(), seed=0)  # must not raise
    assert isinstance(res.reason, str)
    if raised:
        # USAC's essential matrix was scored beside the homography (rh = S_H / (S_H + S_F) < 1)
        assert res.rh < 1.0


def test_essential_ransac_failure_falls_back_to_usac(monkeypatch):
    """When the RANSAC 5-point solver raises, USAC's 5-point path gives the essential matrix."""
    import cv2

    scene = make_scene(1200, 2, "orbit", step=0.25, seed=1)
    ua, ub, _ = _pairs(scene)
    real = cv2.findEssentialMat
    methods = []

    def ransac_broken(p1, p2, K, method, *args, **kwargs):
        methods.append(method)
        if method == cv2.RANSAC:
            raise cv2.error("solvePoly assertion")
        return real(p1, p2, K, method, *args, **kwargs)

    monkeypatch.setattr(cv2, "findEssentialMat", ransac_broken)
    res = reconstruct_two_view(ua, ub, scene.camera.K, InitConfig(), seed=0)
    assert methods == [cv2.RANSAC, cv2.USAC_DEFAULT]
    assert res, res.reason
    assert res.model == "F"
    T_true = scene.T_cam_world(1) @ scene.poses[0]
    assert np.degrees(rotation_angle(res.T_c2_c1[:3, :3].T @ T_true[:3, :3])) < 0.5
