"""APE with Sim(3) alignment on a 100k-vs-100k-pose pair: ``geoexplore evaluate`` vs ``evo_ape tum -as``.

Times the *whole process* of each command (start-up, imports, file parsing,
association, Umeyama, statistics, output), measured in the same run and
interleaved, so machine load hits both alike. Also times the library call
alone, and checks that both tools print the same statistics.

    python benchmarks/bench_ape.py [--poses 100000] [--repeats 5]
"""

import argparse
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _machine import cpu_model


def executable(name: str) -> str:
    """The console script in this interpreter's prefix (skips pyenv's shell shims, which add ~0.1 s)."""
    cand = Path(sys.prefix) / "bin" / name
    return str(cand) if cand.exists() else (shutil.which(name) or name)




def make_pair(folder: Path, n: int, seed: int = 0) -> tuple[Path, Path]:
    from scipy.spatial.transform import Rotation

    from geoexplore.geometry import Sim3, Trajectory
    from geoexplore.io import write_tum

    rng = np.random.default_rng(seed)
    t = 1.4e9 + np.arange(n) * 0.01  # 100 Hz, EuRoC-like epoch stamps
    s = np.arange(n) * 0.01
    xyz = np.c_[3 * np.cos(s / 50), 2 * np.sin(s / 30), 1 + 0.3 * np.sin(s / 10)]
    q = Rotation.from_rotvec(np.c_[0.1 * np.sin(s), 0.1 * np.cos(s / 3), s / 20]).as_quat()
    gt = Trajectory.from_tum_arrays(t, xyz, q)
    S = Sim3(0.4, Rotation.random(random_state=seed).as_matrix(), [1.0, 2.0, 3.0])
    P = S.apply_pose(gt.poses_se3)
    P[:, :3, 3] += rng.normal(0, 0.004, (n, 3))
    est = Trajectory(t + rng.uniform(-0.002, 0.002, n), P)
    return write_tum(folder / "gt.txt", gt), write_tum(folder / "est.txt", est)


def timed(cmd: list[str]) -> tuple[float, str]:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    dt = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr}")
    return dt, proc.stdout


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        gt, est = make_pair(Path(tmp), args.poses)
        geo_cmd = [executable("geoexplore"), "evaluate", str(gt), str(est), "--align", "sim3", "--json"]
        evo_cmd = [executable("evo_ape"), "tum", str(gt), str(est), "-as"]
        timed(geo_cmd)  # warm the page cache and the .pyc files for both
        _, evo_out = timed(evo_cmd)
        geo_times, evo_times = [], []
        for _ in range(args.repeats):
            dt, geo_out = timed(geo_cmd)
            geo_times.append(dt)
            dt, evo_out = timed(evo_cmd)
            evo_times.append(dt)

        res = json.loads(geo_out)["results"][0]["ape"]
        evo_stats = {k: float(v) for k, v in re.findall(r"^\s*(\w+)\s+([-\d.e+]+)\s*$", evo_out, re.M)}
        # evo prints 6 decimals; compare at that precision
        agree = all(abs(res[k] - evo_stats[k]) <= 5e-7 * max(1.0, abs(evo_stats[k])) for k in
                    ("rmse", "mean", "median", "std", "min", "max"))

        from geoexplore.eval.ape import ape
        from geoexplore.io import read_tum

        lib, parse = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            g, e = read_tum(gt), read_tum(est)
            t1 = time.perf_counter()
            ape(g, e, align="sim3")
            lib.append(time.perf_counter() - t1)
            parse.append(t1 - t0)
        startup = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", "import geoexplore.cli.main, geoexplore.eval.evaluate"], check=True)
            startup.append(time.perf_counter() - t0)

    geo_med, evo_med = statistics.median(geo_times), statistics.median(evo_times)
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores, {platform.python_implementation()} "
          f"{platform.python_version()}, shared with other jobs (figures are pessimistic)\n")
    print(f"APE Sim(3), {args.poses:,} vs {args.poses:,} poses, median of {args.repeats} interleaved runs\n")
    print("| what | geoexplore [s] | evo [s] | evo / geoexplore |")
    print("|---|---:|---:|---:|")
    print(f"| whole process (`geoexplore evaluate --json` vs `evo_ape tum -as`) | {geo_med:.3f} | {evo_med:.3f} | "
          f"**{evo_med / geo_med:.1f}x** |")
    print(f"| fastest run | {min(geo_times):.3f} | {min(evo_times):.3f} | {min(evo_times) / min(geo_times):.1f}x |")
    print(f"| of which: interpreter start-up + imports | {statistics.median(startup):.3f} | | |")
    print(f"| of which: parsing both TUM files (`geoexplore.io.read_tum`) | {statistics.median(parse):.3f} | | |")
    print(f"| of which: `geoexplore.eval.ape.ape` (association, Umeyama, statistics) | "
          f"{statistics.median(lib):.3f} | | |")
    print(f"\nrmse geoexplore {res['rmse']:.6f} m, evo {evo_stats.get('rmse', float('nan')):.6f} m; "
          f"statistics agree at evo's printed precision: {agree}")
    return 0 if agree else 1


if __name__ == "__main__":
    sys.exit(main())
