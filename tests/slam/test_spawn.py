"""The SLAM's worker processes start from a user's script that has no ``__main__`` guard."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import geoexplore


def test_workers_start_from_a_script_without_a_main_guard(tmp_path):
    # multiprocessing's spawn would run this script again in each worker (and the worker would die
    # when the script starts another one); the workers must not need the user's __main__
    script = tmp_path / "no_guard.py"
    script.write_text(textwrap.dedent("""
        import numpy as np
        print("top level ran")
        from geoexplore.geometry import EUROC_CAM0
        from geoexplore.slam import ba_worker
        from geoexplore.slam.config import OrbConfig
        from geoexplore.slam.prefetch import FeaturePrefetcher

        ba_worker.BundleAdjustRunner(worker=True).start()
        ba_worker._POOL["warm"].result()  # raises BrokenProcessPool if the worker died
        img = (np.random.default_rng(0).random((480, 752)) * 255).astype(np.uint8)
        with FeaturePrefetcher([img, img], EUROC_CAM0, OrbConfig()) as pre:
            assert pre.active
            _, feats, _ = pre.get(0)
            assert feats is not None and len(feats) > 100
            assert pre.active
        print("workers ok")
    """))
    # the script imports the geoexplore under test, not whatever an editable install points at
    env = {**os.environ, "PYTHONPATH": str(Path(geoexplore.__file__).resolve().parents[1])}
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("top level ran") == 1
    assert "workers ok" in out.stdout
