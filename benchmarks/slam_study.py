"""Rerun the thesis SLAM study (Bialas 2020, ch. 4) on simulator sequences, ORB-SLAM3 beside geoexplore.

    python benchmarks/slam_study.py [--quick] [--runs N] [--work DIR] [--doc docs/slam_study.md]
                                    [--peer-python VENV/bin/python --peer-vocab VOCAB.txt]

Sequences are recorded with ``geoexplore sim record`` (room, testworld and maze; the real EuRoC
trajectories of ../shared/data/euroc_trajectories flown with ``--fit-to-world --heading velocity``,
and the built-in patterns), in easy / medium / difficult variants (``--noise medium|difficult`` and a
higher speed). Each sequence runs ``--runs`` times per system with frames preloaded; the evaluation
toolkit (:mod:`geoexplore.eval`) gives thesis-style Tables 2 and 3 and Figs. 9-13 per sequence; Fig. 14
(ATE and FPS against the image downscale 1.0, 0.75, 0.5) is drawn on the first sequence. The Markdown
goes to ``--doc`` and the images to docs/img/slam_study/. ``--quick`` uses 4 short sequences and 1 run
(about 5 minutes on 2 idle cores); the default is the whole grid with 3 runs (hours).
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
SHARED = REPO.parent / "shared"
sys.path.insert(0, str(HERE))

from bench_slam import machine, run_peer  # noqa: E402

# (name, world, trajectory, variant, duration s); variant -> (noise, pattern speed m/s)
VARIANTS = {"easy": ("none", 0.6), "medium": ("medium", 0.9), "difficult": ("difficult", 1.2)}
NOTES = "## Notes (hand-written; kept when the study is regenerated)"
QUICK = [
    ("room_orbit_easy", "room", "orbit", "easy", 12.0),
    ("testworld_V1_01_easy", "testworld", "V1_01_easy", "easy", 30.0),  # EuRoC flights start hovering
    ("maze_figure8_easy", "maze", "figure8", "easy", 12.0),
    ("room_orbit_medium", "room", "orbit", "medium", 12.0),
]
FULL = [(f"{w}_{t}_{v}", w, t, v, 30.0)
        for w in ("room", "testworld", "maze")
        for t in ("orbit", "figure8", "lawnmower", "V1_01_easy", "MH_01_easy", "V2_01_easy")
        for v in VARIANTS]


def record(seq_dir: Path, world: str, traj: str, variant: str, duration: float) -> Path:
    """``geoexplore sim record`` one sequence (kept when it already exists)."""
    if (seq_dir / "mav0" / "cam0" / "data.csv").is_file():
        return seq_dir
    noise, speed = VARIANTS[variant]
    cmd = [sys.executable, "-m", "geoexplore", "sim", "record", "--world", world, "--out", str(seq_dir),
           "--duration", str(duration), "--noise", noise, "--no-progress", "--overwrite"]
    if traj in ("orbit", "figure8", "lawnmower"):
        cmd += ["--trajectory", traj, "--speed", str(speed)]
    else:
        cmd += ["--trajectory", str(SHARED / "data" / "euroc_trajectories" / f"{traj}.txt"), "--fit-to-world",
                "--heading", "velocity"]
    subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
    return seq_dir


def run_geoexplore(seq, images, out: Path, seed: int, downscale: float = 1.0, prefetch: bool = True) -> dict:
    """One preloaded run; writes trajectory.txt and map.ply into ``out``; returns the figures.

    FPS is wall-clock throughput after initialisation, as the peer's: with ``prefetch`` the
    features come from the worker process (the other core), and the time spent waiting for
    them is inside the measured span. ``cpu_ms`` is the tracking process' CPU only.
    """
    import cv2

    from geoexplore.io.ply import write_ply
    from geoexplore.io.trajectory_files import write_tum
    from geoexplore.slam.config import SlamConfig
    from geoexplore.slam.prefetch import FeaturePrefetcher
    from geoexplore.slam.system import Slam

    cam = seq.camera if downscale == 1.0 else seq.camera.scaled(downscale)
    if downscale != 1.0:
        images = [cv2.resize(im, (cam.width, cam.height), interpolation=cv2.INTER_AREA) for im in images]
    config = SlamConfig(seed=seed)
    slam = Slam(cam, config)
    wall, cpu, n_after, started = 0.0, 0.0, 0, False
    load0 = os.getloadavg()[0]
    t_all = time.perf_counter()
    with FeaturePrefetcher(images, cam, config.orb, worker=prefetch) as frames:
        for i, t in enumerate(seq.timestamps.tolist()[: len(images)]):
            t0, c0 = time.perf_counter(), time.process_time()
            im, feats, _ = frames.get(i)
            r = slam.track(im, t, features=feats)
            if started:
                wall += time.perf_counter() - t0
                cpu += time.process_time() - c0
                n_after += 1
            started = started or r.state == "ok"
    total = time.perf_counter() - t_all
    st = slam.stats()
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "trajectory.txt", slam.trajectory())
    write_ply(out / "map.ply", slam.map_points())
    init = st["init_frame"] if st["init_frame"] is not None else len(images)
    after = max(st["frames"] - init - 1, 0)
    tracked = (st["tracked"] - 1) / after if after else 0.0
    # process CPU time per frame is far less sensitive than wall FPS to other jobs on the cores
    return {"fps": n_after / wall if wall > 0 else None, "time_s": total, "tracked": tracked,
            "points": st["map_points"], "loops": st["loops"], "cpu_ms": 1e3 * cpu / n_after if n_after else None,
            "load": 0.5 * (load0 + os.getloadavg()[0])}


def evaluate(gt_tum: Path, ests: list, out: Path, gt_cloud: Path | None = None, clouds=()) -> dict:
    """The evaluation toolkit over several estimates; returns its results.json.

    Clouds are measured with the local-plane model: the simulator's 200k-point ``gt_cloud.ply``
    leaves up to 6 cm between samples, which the nearest-point distance would report as error
    (docs/evaluation.md).
    """
    from geoexplore.eval.config import EvalConfig
    from geoexplore.eval.evaluate import evaluate_files
    from geoexplore.eval.report import write_report

    rep = evaluate_files(gt_tum, [str(e) for e in ests], EvalConfig(align="sim3", max_diff=0.02, cloud_model="plane"),
                         gt_cloud_path=gt_cloud, est_cloud_paths=[str(c) for c in clouds], sort=True)
    write_report(rep, out, plots=True, overwrite=True)
    res = json.loads((out / "results.json").read_text())
    return res


def study_sequence(args, runs, work: Path, img: Path, name, world, traj, variant, duration):
    """Record (if needed), run and evaluate one sequence; returns (records, tracked rows, figure links)."""
    from geoexplore.eval.tables import RunRecord
    from geoexplore.io.sequences import open_sequence
    from geoexplore.io.trajectory_files import write_tum

    records, tracked_rows, fig_links = [], [], []
    print(f"[study] {name}: recording", file=sys.stderr, flush=True)
    sd = record(work / "seq" / name, world, traj, variant, duration)
    seq = open_sequence(sd)
    images = [seq.image(i) for i in range(len(seq))]
    gt_tum = work / "res" / name / "gt_cam.txt"
    gt_tum.parent.mkdir(parents=True, exist_ok=True)
    write_tum(gt_tum, seq.groundtruth_cam)
    ests, clouds, figs = [], [], {}
    for r in range(runs):
        out = work / "res" / name / f"geoexplore_r{r}"
        print(f"[study] {name}: geoexplore run {r}", file=sys.stderr, flush=True)
        figs[("geoexplore", r)] = run_geoexplore(seq, images, out, seed=r)
        est = out.parent / f"geoexplore_run{r}.txt"
        shutil.copy(out / "trajectory.txt", est)
        ests.append(est)
        clouds.append(out / "map.ply")
        if args.peer_python and args.peer_vocab:
            pout = work / "res" / name / f"orbslam3_r{r}"
            print(f"[study] {name}: ORB-SLAM3 run {r}", file=sys.stderr, flush=True)
            try:
                load0 = os.getloadavg()[0]
                p = run_peer(args.peer_python, str(SHARED / "tools" / "orbslam3_peer"), sd, args.peer_vocab,
                             args.peer_settings, pout)
                p["load"] = 0.5 * (load0 + os.getloadavg()[0])
                pest = pout.parent / f"orbslam3_run{r}.txt"
                if (pout / "est.txt").is_file() and (pout / "est.txt").stat().st_size > 0:
                    shutil.copy(pout / "est.txt", pest)
                    ests.append(pest)
                figs[("orbslam3", r)] = {"fps": p["fps"], "tracked": p["tracked"], "load": p["load"]}
            except subprocess.CalledProcessError as exc:
                print(f"  peer failed: {exc}", file=sys.stderr)
    gt_cloud = sd / "gt_cloud.ply"
    ev = evaluate(gt_tum, ests, work / "res" / name / "eval")
    geo_ests = [e for e in ests if e.name.startswith("geoexplore")]
    evc = evaluate(gt_tum, geo_ests, work / "res" / name / "eval_cloud", gt_cloud, clouds) \
        if gt_cloud.is_file() else None
    # per-estimate APE and cloud medians, keyed by file stem
    ape = _estimates(ev)
    cloud = _estimates(evc) if evc else {}
    for (system, r), f in figs.items():
        stem = f"{system}_run{r}"
        e = ape.get(stem, {})
        c = cloud.get(stem, {})
        records.append(RunRecord(name, "geoexplore" if system == "geoexplore" else "ORB-SLAM3", str(r),
                                 ape_rmse=e.get("rmse"), n_points=f.get("points"),
                                 cloud_median=c.get("cloud_median"), time_s=f.get("time_s"), fps=f.get("fps")))
        tracked_rows.append((name, system, r, f.get("tracked"), f.get("loops"), f.get("fps"), f.get("cpu_ms"),
                             f.get("load")))
    for src_dir, figs_wanted in ((work / "res" / name / "eval", ("fig09", "fig10", "fig11")),
                                 (work / "res" / name / "eval_cloud", ("fig12", "fig13"))):
        for png in sorted(src_dir.glob("fig*.png")) if src_dir.is_dir() else []:
            if png.name[:5] in figs_wanted:
                dst = img / f"{name}_{png.name}"
                shutil.copy(png, dst)
                fig_links.append((name, png.name[:5], dst))
    return records, tracked_rows, fig_links


def _save_sequence(path: Path, runs: int, records, tracked_rows, fig_links) -> None:
    """The sequence's figures as JSON, written atomically: a later run of the study reuses them."""
    from dataclasses import asdict

    data = {"runs": runs, "records": [asdict(r) for r in records], "tracked_rows": [list(r) for r in tracked_rows],
            "fig_links": [[n, f, str(p)] for n, f, p in fig_links]}
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)


def _load_sequence(path: Path, runs: int):
    """(records, tracked rows, figure links) saved by :func:`_save_sequence`, or None (absent, other runs)."""
    from geoexplore.eval.tables import RunRecord

    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if data.get("runs") != runs:
        return None
    return ([RunRecord(**r) for r in data["records"]], [tuple(r) for r in data["tracked_rows"]],
            [(n, f, Path(p)) for n, f, p in data["fig_links"]])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 short sequences, 1 run, Fig. 14 on one sequence")
    ap.add_argument("--runs", type=int, default=None, help="runs per sequence and system (default 3; quick 1)")
    ap.add_argument("--work", default="/tmp/slam_study", help="sequences and raw results")
    ap.add_argument("--doc", default=str(REPO / "docs" / "slam_study.md"))
    ap.add_argument("--img", default=str(REPO / "docs" / "img" / "slam_study"))
    ap.add_argument("--peer-python", default=None, help="python of a venv with pyorbslam3 (orbslam3_peer)")
    ap.add_argument("--peer-vocab", default=None)
    ap.add_argument("--peer-settings", default=str(SHARED / "tools" / "orbslam3_peer" / "settings" / "synth640.yaml"))
    ap.add_argument("--only", nargs="*", default=None, help="run only these sequence names")
    ap.add_argument("--fresh", action="store_true",
                    help="run every sequence again (default: keep the figures an earlier run left in --work)")
    args = ap.parse_args(argv)
    runs = args.runs or (1 if args.quick else 3)
    grid = QUICK if args.quick else FULL
    if args.only:
        grid = [g for g in grid if g[0] in args.only]
    work, img = Path(args.work), Path(args.img)
    img.mkdir(parents=True, exist_ok=True)

    from geoexplore.eval.tables import summarize_runs, to_markdown
    from geoexplore.io.sequences import open_sequence

    records, tracked_rows, fig_links, failures = [], [], [], []
    t_study = time.perf_counter()
    for name, world, traj, variant, duration in grid:
        # each sequence's figures are kept as soon as they exist: a crash or Ctrl-C later loses none,
        # and the next run of the study picks up where this one stopped (--fresh: run them all again)
        saved = work / "res" / name / "study.json"
        got = None if args.fresh else _load_sequence(saved, runs)
        if got is not None:
            print(f"[study] {name}: results of an earlier run kept ({saved})", file=sys.stderr, flush=True)
        else:
            try:
                got = study_sequence(args, runs, work, img, name, world, traj, variant, duration)
            except Exception as exc:  # noqa: BLE001 - one failing sequence must not cost the others
                print(f"[study] {name}: FAILED: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
                failures.append((name, f"{type(exc).__name__}: {exc}"))
                continue
            saved.parent.mkdir(parents=True, exist_ok=True)
            _save_sequence(saved, runs, *got)
        records += got[0]
        tracked_rows += got[1]
        fig_links += got[2]

    # Fig. 14: ATE and FPS against the downscale factor, on the first sequence
    name0 = grid[0][0]
    seq = open_sequence(work / "seq" / name0)
    images = [seq.image(i) for i in range(len(seq))]
    gt_tum = work / "res" / name0 / "gt_cam.txt"
    f14 = []
    for ds in (1.0, 0.75, 0.5):
        out = work / "res" / name0 / f"downscale_{ds}"
        print(f"[study] {name0}: downscale {ds}", file=sys.stderr, flush=True)
        f = run_geoexplore(seq, images, out, seed=0, downscale=ds)
        ev = evaluate(gt_tum, [out / "trajectory.txt"], out / "eval")
        f14.append((ds, next(iter(_estimates(ev).values())).get("rmse"), f["fps"]))
    _plot_fig14(f14, img / "fig14_downscale.png", name0)

    rows = summarize_runs(records)
    doc = _document(args, grid, runs, rows, tracked_rows, fig_links, f14, img, to_markdown, failures,
                    time.perf_counter() - t_study)
    doc_path = Path(args.doc)
    if doc_path.is_file():  # keep the hand-written notes of an earlier version below the generated part
        old = doc_path.read_text()
        if NOTES in old:
            doc += "\n" + old[old.index(NOTES):]
    tmp = doc_path.with_name(doc_path.name + ".tmp")
    tmp.write_text(doc)
    os.replace(tmp, doc_path)
    print(doc)
    return 0


def _estimates(results: dict) -> dict:
    """{file stem: {"rmse": APE RMSE, "cloud_median": ...}} from an evaluation results.json."""
    out = {}
    for e in results.get("results", []):
        stem = Path(str(e.get("name", ""))).name
        ape = e.get("ape") or {}
        cl = e.get("cloud") or {}
        out[stem] = {"rmse": ape.get("rmse"), "cloud_median": cl.get("median")}
    return out


def _plot_fig14(rows, path: Path, name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ds = [r[0] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    ax.plot(ds, [100 * (r[1] or np.nan) for r in rows], "o-", color="C0")
    ax.set_xlabel("image downscale factor")
    ax.set_ylabel("ATE RMSE (Sim3) [cm]", color="C0")
    ax.invert_xaxis()
    ax2 = ax.twinx()
    ax2.plot(ds, [r[2] or np.nan for r in rows], "s--", color="C1")
    ax2.set_ylabel("FPS (excl. init)", color="C1")
    ax.set_title(f"Fig. 14: geoexplore on {name}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _document(args, grid, runs, rows, tracked_rows, fig_links, f14, img, to_markdown, failures,
              elapsed) -> str:
    rel = Path("img") / img.name
    lines = ["# SLAM study: geoexplore and ORB-SLAM3 on simulator sequences (thesis ch. 4)", "",
             f"Generated by `python benchmarks/slam_study.py{' --quick' if args.quick else ''}` "
             f"({runs} run(s) per sequence and system, {elapsed / 60:.1f} min). Machine: {machine()}. "
             "The machine is shared with other jobs: FPS figures are pessimistic.", "",
             "Sequences (`geoexplore sim record`, 640x360, 20 Hz):", ""]
    for name, world, traj, variant, duration in grid:
        noise, speed = VARIANTS[variant]
        how = (f"pattern `{traj}` at {speed} m/s" if traj in ("orbit", "figure8", "lawnmower")
               else f"EuRoC `{traj}` with `--fit-to-world --heading velocity`")
        lines.append(f"- `{name}`: world `{world}`, {how}, noise `{noise}`, first {duration:g} s")
    if failures:
        lines += ["", "Sequences that failed (the study went on without them):", ""]
        lines += [f"- `{name}`: {why}" for name, why in failures]
    lines += ["", "## Tables 2 and 3 (median over runs)", "",
              "APE = ATE RMSE after Sim(3) over all tracked frames (evaluation toolkit); points = map points; "
              "cloud error = median distance of the map points to the ground-truth cloud's local planes "
              "(`--cloud-model plane`: the sampled cloud is sparse) after the trajectory's "
              "Sim(3) (geoexplore only: the peer runner writes no map); FPS = frames after initialisation / wall "
              "time of their processing, frames preloaded.", "", to_markdown(rows),
              "", "Per run: fraction of frames tracked after initialisation, loops closed, FPS, process CPU time "
              "per frame after initialisation (geoexplore; the peer's threads are not measured) and the load "
              "average during the run:", "",
              "| sequence | system | run | tracked | loops | FPS | CPU ms/frame | load |",
              "|---|---|---|---|---|---:|---:|---:|"]

    def num(v, fmt):
        return "–" if v is None else format(v, fmt)

    for name, system, r, tr, loops, fps, cpu_ms, load in tracked_rows:
        tr_txt = f"{100 * tr:.1f} %" if tr is not None else "–"
        lines.append(f"| {name} | {system} | {r} | {tr_txt} | {'' if loops is None else loops} | {num(fps, '.1f')} "
                     f"| {num(cpu_ms, '.1f')} | {num(load, '.1f')} |")
    lines += ["", "FPS ratio geoexplore / ORB-SLAM3 (medians of the runs above):", ""]
    for name, *_ in grid:
        med = {}
        for system in ("geoexplore", "orbslam3"):
            v = [row[5] for row in tracked_rows if row[0] == name and row[1] == system and row[5] is not None]
            med[system] = float(np.median(v)) if v else None
        if med["geoexplore"] and med["orbslam3"]:
            lines.append(f"- `{name}`: {med['geoexplore']:.1f} / {med['orbslam3']:.1f} = "
                         f"**{med['geoexplore'] / med['orbslam3']:.2f}×**")
    lines += ["", "## Fig. 14: ATE and FPS against the image downscale", "",
              "| downscale | ATE RMSE (Sim3) | FPS |", "|---|---|---|"]
    for ds, ate, fps in f14:
        lines.append(f"| {ds} | {'–' if ate is None else f'{100 * ate:.2f} cm'} | "
                     f"{'–' if fps is None else f'{fps:.1f}'} |")
    lines += ["", f"![Fig. 14]({rel}/fig14_downscale.png)", "", "## Figs. 9-13 per sequence", ""]
    titles = {"fig09": "trajectories", "fig10": "APE over time", "fig11": "APE box plot",
              "fig12": "map points, top view", "fig13": "cloud error box plot"}
    for name, fig, path in fig_links:
        lines.append(f"- `{name}` Fig. {int(fig[3:])} ({titles.get(fig, fig)}): ![]({rel}/{path.name})")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
