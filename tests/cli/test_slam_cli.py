"""``geoexplore slam``: outputs, --evaluate, and every bad-input case of issue 4."""

import json
import shutil

import numpy as np
import pytest

from geoexplore.cli.main import main
from geoexplore.geometry import ARDRONE_FRONT, Trajectory
from geoexplore.geometry.transforms import T_BODY_CAM, invert
from geoexplore.io import write_ply

pytest.importorskip("gtsam")


def _write_sequence(root, imgs, stamps, T_world_cam, camera=ARDRONE_FRONT):
    from geoexplore.io.euroc_writer import (
        image_filenames,
        write_euroc_camera_csv,
        write_euroc_groundtruth,
        write_euroc_sensor_yaml,
    )
    from geoexplore.io.images import write_png

    cam_dir = root / "mav0" / "cam0"
    names = image_filenames(stamps)
    for name, im in zip(names, imgs):
        write_png(cam_dir / "data" / name, im)
    write_euroc_camera_csv(cam_dir / "data.csv", stamps, names)
    write_euroc_sensor_yaml(cam_dir / "sensor.yaml", camera, T_BODY_CAM, 20.0)
    gt = Trajectory(stamps, T_world_cam @ invert(T_BODY_CAM))
    write_euroc_groundtruth(root / "mav0" / "state_groundtruth_estimate0" / "data.csv", gt)
    return root


def _render_orbit(n_frames):
    """The first frames of the room orbit (as in tests/slam/test_system.py), camera poses T_world_cam."""
    sim_world = pytest.importorskip("geoexplore.sim.world")
    from geoexplore.sim.patterns import PatternConfig, pattern_trajectory
    from geoexplore.sim.renderer import make_renderer

    world = sim_world.load_world("room")
    traj = pattern_trajectory("orbit", world, PatternConfig(rate_hz=20.0))
    renderer = make_renderer(world, ARDRONE_FRONT)
    try:
        poses = traj.poses_se3[:n_frames] @ T_BODY_CAM
        imgs = [renderer.render(T).grey for T in poses]
    finally:
        renderer.close()
    return traj.timestamps[:n_frames], imgs, poses


@pytest.fixture(scope="module")
def room_seq(tmp_path_factory):
    stamps, imgs, poses = _render_orbit(50)
    seq = _write_sequence(tmp_path_factory.mktemp("room") / "seq", imgs, stamps, poses)
    from geoexplore.sim.world import load_world

    write_ply(seq / "gt_cloud.ply", load_world("room").ground_truth_cloud(200_000))  # as `sim record` writes it
    return seq


@pytest.fixture
def small_seq(tmp_path, shared_data):
    """The first 8 frames of the real static EuRoC sequence, as a writable copy."""
    src = shared_data / "euroc_v101_static" / "mav0"
    dst = tmp_path / "static" / "mav0" / "cam0"
    (dst / "data").mkdir(parents=True)
    rows = [r for r in (src / "cam0" / "data.csv").read_text().splitlines() if r and not r.startswith("#")][:8]
    (dst / "data.csv").write_text("#timestamp [ns],filename\n" + "\n".join(rows) + "\n")
    for r in rows:
        name = r.split(",")[1].strip()
        shutil.copy(src / "cam0" / "data" / name, dst / "data" / name)
    shutil.copy(src / "cam0" / "sensor.yaml", dst / "sensor.yaml")
    return tmp_path / "static", [r.split(",")[1].strip() for r in rows]


def test_outputs_and_evaluate(room_seq, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["slam", str(room_seq), "--out", str(out), "--evaluate", "--seed", "1"]) == 0
    for name in ("trajectory.txt", "keyframes.txt", "map.ply", "timing.csv", "stats.json", "evaluation.json"):
        assert (out / name).is_file(), name
    stats = json.loads((out / "stats.json").read_text())
    for key in ("frames", "tracked", "lost", "keyframes", "map_points", "loops", "maps", "init_time_s",
                "fps_excl_init"):
        assert key in stats
    assert stats["frames"] == 50 and stats["tracked"] >= 30
    from geoexplore.io.ply import read_ply
    from geoexplore.io.trajectory_files import read_tum

    traj = read_tum(out / "trajectory.txt")
    assert len(traj) == stats["tracked"]
    assert len(read_ply(out / "map.ply")) == stats["map_points"]
    lines = (out / "timing.csv").read_text().splitlines()
    assert lines[0].startswith("frame,timestamp,ms,state,keyframe")
    assert len(lines) == 51
    ev = json.loads((out / "evaluation.json").read_text())
    assert ev["ate"]["ape"]["rmse"] < 0.05
    nn, plane = ev["cloud"], ev["cloud_plane"]
    assert (nn["model"], plane["model"]) == ("nn", "plane") and nn["n_points"] == plane["n_points"] > 0
    assert plane["median"] < nn["median"] and 0.005 < nn["gt_spacing"] < 0.05
    printed = capsys.readouterr().out
    assert "ATE (Sim3) RMSE" in printed and "to its local planes" in printed


@pytest.mark.parametrize("flag", ["--no-prefetch", "--no-ba-worker"])
def test_worker_processes_give_the_inline_result(room_seq, tmp_path, flag):
    """Features extracted ahead, and local BA solved, in worker processes: same outputs as inline, byte for byte.

    The BA lands 3 frames after its keyframe either way, so where it ran cannot show in the result.
    """
    outs = []
    for flags in ([], [flag]):
        out = tmp_path / ("inline" if flags else "worker")
        assert main(["slam", str(room_seq), "--out", str(out), "--seed", "3", *flags]) == 0
        outs.append(out)
    for name in ("trajectory.txt", "keyframes.txt", "map.ply"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name
    stats = json.loads((outs[0] / "stats.json").read_text())
    assert stats["tracked"] > 30 and stats["keyframes"] >= 5
    assert stats["config"]["ba_worker"] is True and stats["config"]["mapping"]["ba_lag_frames"] == 3
    assert stats["config"]["loop"]["global_ba_lag_frames"] == 40  # a loop's GBA beside tracking by default
    ba = json.loads((outs[1] / "stats.json").read_text())["local_ba"]
    assert stats["local_ba"]["count"] == ba["count"] > 0
    assert stats["local_ba"]["in_worker"] == stats["local_ba"]["count"]
    assert ba["in_worker"] == (0 if flag == "--no-ba-worker" else ba["count"])


@pytest.mark.parametrize("flag", ["--ba-lag", "--global-ba-lag"])
def test_lags_must_not_be_negative(room_seq, tmp_path, capsys, flag):
    assert main(["slam", str(room_seq), "--out", str(tmp_path / "o"), flag, "-1"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith(f"{flag} must be >= 0, got -1")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("flag, value, low", [("--features", "0", 1), ("--seed", "-3", 0)])
def test_features_and_seed_out_of_range_name_the_flag(room_seq, tmp_path, capsys, flag, value, low):
    assert main(["slam", str(room_seq), "--out", str(tmp_path / "o"), flag, value]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith(f"{flag} must be >= {low}, got {value}")
    assert not (tmp_path / "o").exists()


def test_global_ba_lag_flag_sets_the_loop_config(room_seq, tmp_path):
    assert main(["slam", str(room_seq), "--out", str(tmp_path / "o"), "--max-frames", "4", "--global-ba-lag", "0"]) == 0
    assert json.loads((tmp_path / "o" / "stats.json").read_text())["config"]["loop"]["global_ba_lag_frames"] == 0


def test_prefetcher_order_and_unreadable_frames(small_seq, tmp_path):
    from geoexplore.errors import InputFormatError
    from geoexplore.geometry import EUROC_CAM0
    from geoexplore.slam.config import OrbConfig
    from geoexplore.slam.orb import OrbExtractor
    from geoexplore.slam.prefetch import FeaturePrefetcher

    root, names = small_seq
    data = root / "mav0" / "cam0" / "data"
    (data / names[1]).write_bytes(b"not a png")
    paths = [data / n for n in names[:3]]
    with FeaturePrefetcher(paths, EUROC_CAM0, OrbConfig()) as pre:
        assert pre.active
        img, feats, shape = pre.get(0)
        assert shape == (480, 752) and img.shape == (480, 752)
        ref = OrbExtractor(OrbConfig(), EUROC_CAM0)(img)
        assert np.array_equal(feats.uv, ref.uv) and np.array_equal(feats.descriptors, ref.descriptors)
        with pytest.raises(InputFormatError, match=names[1]):
            pre.get(1)
        with pytest.raises(ValueError, match="in order"):
            pre.get(0)


def test_corrupt_image_is_skipped_as_lost(small_seq, tmp_path, caplog):
    root, names = small_seq
    (root / "mav0/cam0/data" / names[3]).write_bytes(b"\x89PNG not really")
    out = tmp_path / "out"
    assert main(["slam", str(root), "--out", str(out)]) == 0
    stats = json.loads((out / "stats.json").read_text())
    assert stats["unreadable"] == 1 and stats["frames"] == 8
    rows = (out / "timing.csv").read_text().splitlines()[1:]
    assert rows[3].split(",")[3] == "lost"


def test_missing_images_error_or_skip(small_seq, tmp_path, capsys):
    root, names = small_seq
    (root / "mav0/cam0/data" / names[2]).unlink()
    (root / "mav0/cam0/data" / names[5]).unlink()
    assert main(["slam", str(root), "--out", str(tmp_path / "a")]) == 1
    err = capsys.readouterr().err
    assert "2 of 8" in err and "--skip-missing" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "a").exists()
    assert main(["slam", str(root), "--out", str(tmp_path / "b"), "--skip-missing"]) == 0
    stats = json.loads((tmp_path / "b" / "stats.json").read_text())
    assert stats["frames"] == 6 and stats["missing_images"] == 2


def test_calibration_of_wrong_shape(small_seq, tmp_path, capsys):
    root, _ = small_seq
    y = root / "mav0/cam0/sensor.yaml"
    y.write_text(y.read_text().replace("intrinsics: [458.654, 457.296, 367.215, 248.375]", "intrinsics: [458.654, 1]"))
    assert main(["slam", str(root), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "intrinsics" in err and len(err.strip().splitlines()) == 1


def test_fewer_than_two_frames(small_seq, tmp_path, capsys):
    root, names = small_seq
    assert main(["slam", str(root), "--out", str(tmp_path / "o"), "--max-frames", "1"]) == 1
    assert "max-frames" in capsys.readouterr().err
    for n in names[1:]:
        (root / "mav0/cam0/data" / n).write_bytes(b"garbage")
    assert main(["slam", str(root), "--out", str(tmp_path / "p")]) == 1
    err = capsys.readouterr().err
    assert "readable frame" in err and not (tmp_path / "p").exists()


def test_not_a_sequence(tmp_path, capsys):
    assert main(["slam", str(tmp_path), "--out", str(tmp_path / "o")]) == 1
    assert "not a EuRoC" in capsys.readouterr().err


def test_output_frame_convention(room_seq, tmp_path):
    """trajectory.txt is in the SLAM frame: its first pose is the identity (the first keyframe)."""
    from geoexplore.io.trajectory_files import read_tum

    out = tmp_path / "o"
    assert main(["slam", str(room_seq), "--out", str(out), "--max-frames", "25"]) == 0
    kf = read_tum(out / "keyframes.txt")
    assert np.allclose(kf.poses_se3[0], np.eye(4), atol=1e-6)


def test_save_map_then_localize(room_seq, tmp_path, capsys):
    """--save-map writes a map; --load-map --localize tracks the same sequence against it, frozen."""
    mp = tmp_path / "room.npz"
    assert main(["slam", str(room_seq), "--out", str(tmp_path / "a"), "--save-map", str(mp)]) == 0
    assert mp.is_file()
    first = json.loads((tmp_path / "a" / "stats.json").read_text())
    assert main(["slam", str(room_seq), "--out", str(tmp_path / "b"), "--load-map", str(mp), "--localize",
                 "--evaluate"]) == 0
    st = json.loads((tmp_path / "b" / "stats.json").read_text())
    assert st["localization_only"] and st["keyframes"] == first["keyframes"]
    assert st["map_points"] == first["map_points"]
    assert st["tracked"] >= 0.9 * st["frames"]
    ev = json.loads((tmp_path / "b" / "evaluation.json").read_text())
    assert ev["ate_rmse_percent_of_path"] < 1.0
    capsys.readouterr()
    assert main(["slam", str(room_seq), "--out", str(tmp_path / "c"), "--localize"]) == 1
    assert "--load-map" in capsys.readouterr().err
