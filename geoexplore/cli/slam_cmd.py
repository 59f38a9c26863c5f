"""``geoexplore slam``: run the monocular ORB SLAM over a EuRoC ASL or TUM sequence.

::

    geoexplore slam SEQUENCE_DIR --out DIR [--downscale F] [--max-frames N] [--seed S] [--evaluate]
                    [--save-map FILE.npz] [--load-map FILE.npz [--localize]]

Writes ``trajectory.txt`` and ``keyframes.txt`` (TUM, camera poses in the SLAM frame),
``map.ply``, ``timing.csv`` and ``stats.json`` atomically into ``DIR``. Cheap to import:
the library is imported inside :func:`run`.
"""

import json
import sys


def add_parser(sub):
    p = sub.add_parser(
        "slam",
        help="run monocular ORB SLAM over an image sequence",
        description="Monocular ORB SLAM (ORB-SLAM2-style front end, GTSAM back end) over a EuRoC ASL or TUM RGB-D "
                    "sequence (auto-detected). Writes trajectory.txt, keyframes.txt (TUM, camera poses in the SLAM "
                    "frame), map.ply, timing.csv and stats.json.",
    )
    p.add_argument("sequence", metavar="SEQUENCE_DIR", help="EuRoC ASL folder (with mav0/) or TUM folder (rgb.txt)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (written atomically)")
    p.add_argument("--overwrite", action="store_true", help="replace DIR if it exists")
    p.add_argument("--downscale", type=float, default=1.0, metavar="F", help="resize images by F (e.g. 0.5)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="use only the first N frames")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seeds every RANSAC (default 0)")
    p.add_argument("--features", type=int, default=1000, metavar="N", help="ORB features per frame (default 1000)")
    p.add_argument("--extractor", choices=["orbslam", "opencv"], default="orbslam",
                   help="ORB-SLAM-style extractor (default) or plain cv2.ORB_create")
    p.add_argument("--no-local-ba", action="store_true", help="disable local bundle adjustment")
    p.add_argument("--no-prefetch", action="store_true",
                   help="extract features in the tracking process (default: a worker process reads and extracts "
                        "the next frames on the other core; same result)")
    p.add_argument("--no-ba-worker", action="store_true",
                   help="solve local BA in the tracking process (default: a worker process solves it beside "
                        "tracking on the other core; same result)")
    p.add_argument("--ba-lag", type=int, default=None, metavar="N",
                   help="apply each local BA N frames after its keyframe (default 3; 0: at once, tracking waits)")
    p.add_argument("--global-ba-lag", type=int, default=None, metavar="N",
                   help="apply a loop's (or map merge's) global BA at least N frames after it, more for a big "
                        "map (default 40; 0: at once, tracking waits)")
    p.add_argument("--evaluate", action="store_true",
                   help="ATE after Sim(3) against the sequence's ground truth (+ cloud accuracy with gt_cloud.ply)")
    p.add_argument("--skip-missing", action="store_true", help="drop listed images that are missing on disk")
    p.add_argument("--camera", default="cam0", help="EuRoC camera folder (default cam0)")
    p.add_argument("--save-map", default=None, metavar="FILE.npz", help="write the final map (docs/slam_backend.md)")
    p.add_argument("--load-map", default=None, metavar="FILE.npz", help="start from a map saved with --save-map")
    p.add_argument("--localize", action="store_true",
                   help="localisation only: track against the --load-map map, frozen (no new keyframes/points)")
    p.set_defaults(run=run)


def _with_lag(config, field: str, frames, flag: str):
    """``config`` with its lag ``field`` set from the CLI's ``flag`` (None: the default)."""
    import dataclasses

    from geoexplore.errors import SlamError

    if frames is None:
        return config
    if frames < 0:
        raise SlamError(f"{flag} must be >= 0, got {frames}")
    return dataclasses.replace(config, **{field: frames})


def _progress_bar(total_hint=None):
    if not sys.stderr.isatty():
        return None, None
    from tqdm import tqdm

    bar = tqdm(total=total_hint, unit="frame", file=sys.stderr, dynamic_ncols=True)

    def progress(done, total):
        bar.total = total
        bar.n = done
        bar.refresh()

    return bar, progress


def _timing_csv(run) -> str:
    lines = ["frame,timestamp,ms,state,keyframe,extraction,matching,pose_optimization,local_ba,mapping,loop_closing"]
    for i, (t, r) in enumerate(zip(run.timings, run.results)):
        st = t.stages
        lines.append(f"{i},{r.timestamp!r},{t.total:.3f},{r.state},{int(r.is_keyframe)},"
                     + ",".join(f"{st.get(k, 0.0):.3f}" for k in ("extraction", "matching", "pose_optimization",
                                                                  "local_ba", "mapping", "loop_closing")))
    return "\n".join(lines) + "\n"


def _evaluate(seq, run, seq_dir):
    from pathlib import Path

    from geoexplore.errors import EvaluationError
    from geoexplore.eval.ape import ape
    from geoexplore.eval.cloud import build_gt_index, cloud_accuracy, gt_spacing
    from geoexplore.io.ply import read_ply

    gt = seq.groundtruth_cam  # EuRoC: T_world_body @ T_body_cam; TUM: already the camera
    if gt is None:
        raise EvaluationError(f"{seq_dir}: --evaluate needs ground truth, the sequence has none")
    if len(run.trajectory) < 3:
        raise EvaluationError(f"{seq_dir}: only {len(run.trajectory)} tracked frames; nothing to evaluate")
    res = ape(gt, run.trajectory, align="sim3", max_diff=0.02, ref_name="ground truth", est_name="trajectory.txt")
    out = {"ate": res.as_dict(), "path_length_m": float(gt.subset(res.matches.ref_index).path_length)}
    out["ate_rmse_percent_of_path"] = 100.0 * res.stats.rmse / max(out["path_length_m"], 1e-12)
    gt_cloud = Path(seq_dir) / "gt_cloud.ply"
    if not gt_cloud.is_file() and seq.root is not None:
        gt_cloud = Path(seq.root) / "gt_cloud.ply"
    if gt_cloud.is_file() and len(run.map_points):
        # both models: the thesis' nearest point, and the local plane, which a simulator's sampled
        # cloud needs (200k points leave centimetres between samples; docs/evaluation.md)
        tree = build_gt_index(read_ply(gt_cloud), str(gt_cloud))
        spacing = gt_spacing(tree)
        for key, model in (("cloud", "nn"), ("cloud_plane", "plane")):
            out[key] = cloud_accuracy(run.map_points, alignment=res.alignment, tree=tree, model=model,
                                      spacing=spacing).as_dict()
    return out


def run(args) -> int:
    import dataclasses
    import logging

    from geoexplore.errors import InputFormatError, SlamError
    from geoexplore.io.atomic import atomic_directory, atomic_write_text
    from geoexplore.io.ply import write_ply
    from geoexplore.io.sequences import open_sequence
    from geoexplore.io.trajectory_files import write_tum
    from geoexplore.slam.config import LoopConfig, MappingConfig, OrbConfig, SlamConfig
    from geoexplore.slam.system import run_sequence

    log = logging.getLogger("geoexplore.cli.slam")
    if args.max_frames is not None and args.max_frames < 2:
        raise SlamError(f"--max-frames must be >= 2, got {args.max_frames}")
    if not args.downscale > 0 or args.downscale > 4:
        raise SlamError(f"--downscale must be in (0, 4], got {args.downscale}")
    if args.features < 1:
        raise SlamError(f"--features must be >= 1, got {args.features}")
    if args.seed < 0:
        raise SlamError(f"--seed must be >= 0, got {args.seed}")
    try:
        seq = open_sequence(args.sequence, skip_missing=args.skip_missing, camera=args.camera)
    except InputFormatError as exc:
        msg = str(exc)
        if "missing" in msg and not args.skip_missing:
            msg = msg.replace("pass skip_missing=True to drop them", "pass --skip-missing to drop them")
        raise InputFormatError(msg) from exc
    if seq.missing_images():
        log.warning("%s: skipped %d listed but missing images", args.sequence, len(seq.missing_images()))
    if args.localize and not args.load_map:
        raise SlamError("--localize needs --load-map FILE.npz (a map to localise against)")
    mapping = _with_lag(MappingConfig(), "ba_lag_frames", args.ba_lag, "--ba-lag")
    loop = _with_lag(LoopConfig(), "global_ba_lag_frames", args.global_ba_lag, "--global-ba-lag")
    config = SlamConfig(orb=OrbConfig(n_features=args.features, method=args.extractor), mapping=mapping, loop=loop,
                        seed=args.seed, local_ba=not args.no_local_ba, localization_only=args.localize,
                        ba_worker=not args.no_ba_worker)
    bar, progress = _progress_bar()
    try:
        result = run_sequence(seq, config, downscale=args.downscale, max_frames=args.max_frames, progress=progress,
                              load_map=args.load_map, save_map=args.save_map, prefetch=not args.no_prefetch)
    finally:
        if bar is not None:
            bar.close()
    stats = dict(result.stats)
    stats["sequence"] = str(args.sequence)
    stats["missing_images"] = len(seq.missing_images())
    stats["config"] = dataclasses.asdict(config)
    evaluation = _evaluate(seq, result, args.sequence) if args.evaluate else None
    with atomic_directory(args.out, overwrite=args.overwrite) as tmp:
        header = "# SLAM-frame camera poses T_world_cam (world = first keyframe's camera): t tx ty tz qx qy qz qw"
        write_tum(tmp / "trajectory.txt", result.trajectory, header=header)
        write_tum(tmp / "keyframes.txt", result.keyframes, header=header)
        write_ply(tmp / "map.ply", result.map_points)
        atomic_write_text(tmp / "timing.csv", _timing_csv(result))
        atomic_write_text(tmp / "stats.json", json.dumps(stats, indent=2, default=float) + "\n")
        if evaluation is not None:
            atomic_write_text(tmp / "evaluation.json", json.dumps(evaluation, indent=2, default=float) + "\n")
    fps = stats.get("fps_excl_init")
    fps_txt = f"{fps:.1f}" if fps else "n/a"
    print(f"{stats['frames']} frames: {stats['tracked']} tracked, {stats['lost']} lost, "
          f"{stats['keyframes']} keyframes, {stats['map_points']} map points, {stats['maps']} map(s); "
          f"{fps_txt} FPS excluding initialisation -> {args.out}")
    if evaluation is not None:
        a = evaluation["ate"]["ape"]
        line = f"ATE (Sim3) RMSE {a['rmse']:.4f} m over {a['n_matched']} poses " \
               f"({evaluation['ate_rmse_percent_of_path']:.2f}% of {evaluation['path_length_m']:.2f} m)"
        if "cloud" in evaluation:
            c, cp = evaluation["cloud"], evaluation["cloud_plane"]
            line += (f"; map points' median distance to the GT cloud {c['median']:.4f} m (nearest point; "
                     f"GT spacing {c['gt_spacing']:.4f} m), {cp['median']:.4f} m to its local planes")
        print(line)
    return 0
