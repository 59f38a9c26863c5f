"""Fast, blurred flight keeps its scale (records 6 s of the room figure 8 and runs the SLAM on it, ~10 s).

The sequence is the study's ``room_figure8_difficult`` (benchmarks/slam_study.py) cut to 6 s: 1.2 m/s,
the ``difficult`` noise (blur, noise, exposure). With local BA on every second keyframe its scale
collapsed 30x between 1.5 and 4.5 s while tracking went on "ok" (ATE over the first 6 s 76 cm);
BA on every keyframe (``MappingConfig.ba_every=1``) holds it.
"""

import json
import subprocess
import sys

import numpy as np
import pytest


@pytest.fixture(scope="module")
def fast_room_run(tmp_path_factory):
    pytest.importorskip("moderngl")
    root = tmp_path_factory.mktemp("fast_room")
    seq, out = root / "seq", root / "run"
    subprocess.run([sys.executable, "-m", "geoexplore", "sim", "record", "--world", "room", "--out", str(seq),
                    "--duration", "6.0", "--noise", "difficult", "--no-progress", "--overwrite", "--trajectory",
                    "figure8", "--speed", "1.2"], check=True, stdout=subprocess.DEVNULL)
    subprocess.run([sys.executable, "-m", "geoexplore", "slam", str(seq), "--out", str(out), "--evaluate"],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return seq, out


def test_scale_holds_through_fast_blurred_flight(fast_room_run):
    from geoexplore.io.sequences import open_sequence
    from geoexplore.io.trajectory_files import read_tum

    seq_dir, out = fast_room_run
    gt = open_sequence(seq_dir).groundtruth_cam
    est = read_tum(out / "trajectory.txt")
    gt_xyz = gt.poses_se3[np.searchsorted(gt.timestamps, est.timestamps).clip(0, len(gt) - 1), :3, 3]
    xyz = est.poses_se3[:, :3, 3]
    # metres flown per SLAM unit, over 0.5 s steps: one number if the scale holds
    step = 10
    ratio = (np.linalg.norm(gt_xyz[step::step] - gt_xyz[:-step:step], axis=1)
             / np.linalg.norm(xyz[step::step] - xyz[:-step:step], axis=1))
    assert ratio.max() / ratio.min() < 1.5, ratio.round(2)
    ev = json.loads((out / "evaluation.json").read_text())
    assert ev["ate"]["ape"]["rmse"] <= 0.05
