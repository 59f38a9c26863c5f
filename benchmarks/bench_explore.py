"""Exploration benchmark: oracle coverage per world, realtime factor, ``gain`` vs ``nearest`` time to 90 %.

Run: python benchmarks/bench_explore.py [--worlds room testworld] [--seeds 0 1 2] [--max-time room=150 ...]
     [--policies gain nearest] [--jobs 2] [--json out.json]
     [--oracle-follower drone|slam] [--follower-set cruise_speed=1.0 ...]

Every (world, seed) runs with each policy on the same world and seed in oracle mode (the planner
judged alone). Prints one Markdown table per world and a summary with the ratio
t90(nearest) / t90(gain) (FUEL reports 4-6x over classic frontier exploration), per seed, their
median, and the ratio of the median t90s. The simulated-time figures (coverage, t90) do not
depend on the machine or on ``--jobs`` (every run is deterministic by seed); the wall-clock ones
(realtime factor, replan ms) do, and the machine is shared while this runs.
"""

import argparse
import json
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor

from _machine import machine_line

DEFAULT_MAX_TIME = {"room": 150.0, "maze": 300.0, "testworld": 900.0}


def machine() -> str:
    return machine_line()


def run_one(world, policy, seed, max_time, oracle_follower=None, follower_set=None):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from geoexplore.explore import ExploreConfig, run_exploration
    from geoexplore.planning.follower import FollowerConfig

    kw = {} if oracle_follower is None else {"oracle_follower": oracle_follower}
    if follower_set:  # the drone-limit follower with some fields changed (both policies alike)
        kw["follower"] = FollowerConfig.without_slam(**follower_set)
    t0 = time.perf_counter()
    rep = run_exploration(ExploreConfig(world=world, mode="oracle", policy=policy, seed=seed, max_time_s=max_time,
                                        **kw))
    d = rep.data
    return {"world": world, "policy": policy, "seed": seed, "coverage": d["coverage"],
            "surface_coverage": d["surface_coverage"], "collisions": d["collisions"],
            "t50": d["time_to_coverage_s"].get("0.5"), "t90": d["time_to_coverage_s"]["0.9"],
            "t95": d["time_to_coverage_s"]["0.95"],
            "sim_time_s": d["sim_time_s"], "wall_s": time.perf_counter() - t0, "rtf": d["realtime_factor"],
            "path_length_m": d["path_length_m"], "terminated": d["terminated"], "replan_ms": d["replan_ms_median"]}


def fmt(v, spec=".1f", none="—"):
    return none if v is None else format(v, spec)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", nargs="+", default=["room", "testworld"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--policies", nargs="+", default=["gain", "nearest"])
    ap.add_argument("--max-time", nargs="*", default=[], help="WORLD=SECONDS overrides")
    ap.add_argument("--jobs", type=int, default=1, help="runs in parallel (processes); results do not change")
    ap.add_argument("--json", default=None, help="also write the rows as JSON")
    ap.add_argument("--oracle-follower", choices=["drone", "slam"], default=None,
                    help="ExploreConfig.oracle_follower (default: the config's)")
    ap.add_argument("--follower-set", nargs="*", default=[],
                    help="FIELD=VALUE overrides of FollowerConfig.without_slam() (implies the drone follower)")
    args = ap.parse_args(argv)
    limits = dict(DEFAULT_MAX_TIME)
    for kv in args.max_time:
        k, v = kv.split("=")
        limits[k] = float(v)
    fset = {}
    for kv in args.follower_set:
        k, v = kv.split("=")
        fset[k] = v.lower() == "true" if v.lower() in ("true", "false") else float(v)
    of = "drone" if fset else args.oracle_follower
    jobs = [(w, p, s, limits.get(w, 300.0), of, fset or None)
            for w in args.worlds for s in args.seeds for p in args.policies]

    def note(r):
        print(f"# {r['world']} {r['policy']} seed {r['seed']}: coverage {r['coverage']:.3f}, t90 {fmt(r['t90'])} s, "
              f"collisions {r['collisions']}, rtf {fmt(r['rtf'], '.2f')}", file=sys.stderr, flush=True)

    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(run_one, *j) for j in jobs]
            rows = []
            for f in futures:  # in job order: the tables do not depend on which run ended first
                rows.append(f.result())
                note(rows[-1])
    else:
        rows = []
        for j in jobs:
            rows.append(run_one(*j))
            note(rows[-1])
    print(f"Machine: {machine()} (shared with other jobs while measuring: wall-clock figures are pessimistic)")
    print(f"Oracle follower: {of or 'config default'}{(' with ' + ' '.join(args.follower_set)) if fset else ''}\n")
    for world in args.worlds:
        print(f"### {world} (oracle mode, max {limits.get(world, 300.0):g} sim s)\n")
        print("| policy | seed | coverage | surface | collisions | t90 [s] | t95 [s] | path [m] | realtime x | "
              "replan ms | end |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            if r["world"] == world:
                print(f"| {r['policy']} | {r['seed']} | {100 * r['coverage']:.1f} % "
                      f"| {100 * r['surface_coverage']:.1f} % | {r['collisions']} | {fmt(r['t90'])} "
                      f"| {fmt(r['t95'])} | {r['path_length_m']:.1f} "
                      f"| {fmt(r['rtf'], '.2f')} | {fmt(r['replan_ms'], '.0f')} | {r['terminated']} |")
        print()
    if "gain" in args.policies and "nearest" in args.policies:
        print("### gain vs nearest: time to 90 % coverage (same world and seed)\n")
        print("| world | seed | t90 gain [s] | t90 nearest [s] | nearest / gain |")
        print("|---|---|---|---|---|")
        for world in args.worlds:
            ratios, tg, tn_all = [], [], []
            for seed in args.seeds:
                g = next(r for r in rows if r["world"] == world and r["seed"] == seed and r["policy"] == "gain")
                n = next(r for r in rows if r["world"] == world and r["seed"] == seed and r["policy"] == "nearest")
                tn = n["t90"] if n["t90"] is not None else n["sim_time_s"]  # never reached: at least the budget
                ratio = tn / g["t90"] if g["t90"] else None
                if ratio is not None:
                    ratios.append(ratio)
                    tg.append(g["t90"])
                    tn_all.append(tn)
                mark = "" if n["t90"] is not None else " (nearest never reached 90 %: >=)"
                print(f"| {world} | {seed} | {fmt(g['t90'])} | {fmt(n['t90'])} | {fmt(ratio, '.2f')}{mark} |")
            if ratios:
                print(f"| {world} | median | {statistics.median(tg):.1f} | {statistics.median(tn_all):.1f} "
                      f"| {statistics.median(ratios):.2f} (median t90 ratio "
                      f"{statistics.median(tn_all) / statistics.median(tg):.2f}) |")
        print()
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
