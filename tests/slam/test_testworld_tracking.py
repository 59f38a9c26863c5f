"""Issue 4's targets on the study's testworld sequence (slow: records 30 s and runs the SLAM on 601 frames).

The sequence is the quick study's ``testworld_V1_01_easy`` (benchmarks/slam_study.py): world testworld,
the real EuRoC V1_01_easy trajectory with ``--fit-to-world --heading velocity``, no noise, first 30 s.
The targets are not met yet: the test is a strict xfail on the assertions, so it reports when a change
makes them hold (and fails on any other error).
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

TRAJ = Path(__file__).resolve().parents[3] / "shared" / "data" / "euroc_trajectories" / "V1_01_easy.txt"


@pytest.fixture(scope="module")
def testworld_sequence(tmp_path_factory):
    pytest.importorskip("moderngl")
    if not TRAJ.is_file():
        pytest.skip(f"{TRAJ} not found")
    out = tmp_path_factory.mktemp("testworld") / "seq"
    subprocess.run([sys.executable, "-m", "geoexplore", "sim", "record", "--world", "testworld", "--out", str(out),
                    "--duration", "30.0", "--noise", "none", "--no-progress", "--overwrite", "--trajectory",
                    str(TRAJ), "--fit-to-world", "--heading", "velocity"], check=True, stdout=subprocess.DEVNULL)
    return out


REASON = ("testworld V1_01, velocity heading capped at 45 deg/s, slow forward flight (issue 4): on the study grid's "
          "copy of this flight, seed 0, 96 % tracked after init (session 6: 86 %), ATE 2.3 % of the path (17 %), "
          "cloud median 1.2 m (4.2 m): scale drift at low parallax; far points")


@pytest.mark.xfail(strict=True, raises=AssertionError, reason=REASON)
@pytest.mark.slow
def test_testworld_v101_meets_issue_targets(testworld_sequence, tmp_path):
    out = tmp_path / "run"
    subprocess.run([sys.executable, "-m", "geoexplore", "slam", str(testworld_sequence), "--out", str(out),
                    "--evaluate"], check=True, stdout=subprocess.DEVNULL)
    stats = json.loads((out / "stats.json").read_text())
    ev = json.loads((out / "evaluation.json").read_text())
    init = stats["init_frame"]
    assert init is not None
    after = stats["frames"] - init - 1
    assert (stats["tracked"] - 1) / after >= 0.95
    assert ev["ate_rmse_percent_of_path"] <= 1.0
    assert ev["cloud_plane"]["median"] <= 0.05  # the sampled cloud is 16 cm between points here: local planes
