"""``geoexplore evaluate``: APE after alignment, cloud accuracy, tables and plots.

Cheap to import: the library (numpy, scipy, matplotlib) is imported inside :func:`run`.
"""

import sys

ALIGN_CHOICES = ("sim3", "se3", "scale", "none")
FORMAT_CHOICES = ("auto", "tum", "euroc", "kitti")
CLOUD_MODEL_CHOICES = ("nn", "plane")  # geoexplore.eval.cloud.CLOUD_MODELS, without importing numpy


def add_parser(sub):
    p = sub.add_parser(
        "evaluate",
        help="evaluate estimated trajectories (and map clouds) against ground truth",
        description="APE (translation) after Sim(3)/SE(3)/scale alignment, numerically equal to evo_ape; "
                    "cloud accuracy of every estimated point after the trajectory's alignment; "
                    "thesis-style tables and plots.",
    )
    p.add_argument("gt", metavar="GT", help="ground-truth trajectory (TUM, EuRoC ASL data.csv or KITTI)")
    p.add_argument("est", metavar="EST", nargs="+", help="estimated trajectories, same format family as GT")
    p.add_argument("--format", choices=FORMAT_CHOICES, default="auto", help="trajectory file format (default: auto)")
    p.add_argument("--align", choices=ALIGN_CHOICES, default="sim3",
                   help="alignment: sim3 (monocular default, evo -as), se3 (-a), scale (-s), none")
    p.add_argument("--n-align", type=int, default=None, metavar="N",
                   help="fit the alignment on the first N matched poses only (evo -n)")
    p.add_argument("--max-diff", type=float, default=0.01, metavar="S",
                   help="largest stamp gap for a match, seconds (default 0.01)")
    p.add_argument("--offset", type=float, default=0.0, metavar="S",
                   help="added to the estimate's stamps before matching, seconds")
    p.add_argument("--gt-cloud", default=None, metavar="G.ply", help="ground-truth point cloud")
    p.add_argument("--est-cloud", nargs="+", default=[], metavar="E.ply",
                   help="estimated map cloud(s), one per EST, in EST order")
    p.add_argument("--sample", type=int, default=None, metavar="N",
                   help="evaluate only N random cloud points (the thesis' protocol)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed for --sample (default 0)")
    p.add_argument("--cloud-model", choices=CLOUD_MODEL_CHOICES, default="nn",
                   help="cloud distance: nn, to the nearest ground-truth point (the thesis', default); plane, "
                        "to the local plane of the nearest ones (CloudCompare's local model), for sparse ground truth")
    p.add_argument("--plots", action="store_true", help="write the thesis-style PNG plots to --out")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write results.json, results.md, summary.csv, per_estimate.csv (and plots) here")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    p.add_argument("--sort", action="store_true", help="sort unsorted stamps instead of rejecting the file")
    p.set_defaults(run=run)


class _Progress:
    """A tqdm bar on stderr (terminals only) that appears once the work has taken half a second.

    A small daemon thread redraws the bar, so it also shows up (with what is
    being done) while one long call runs, e.g. parsing a large file.
    """

    DELAY = 0.5
    INTERVAL = 0.2

    def __init__(self, enabled: bool | None = None):
        self._enabled = sys.stderr.isatty() if enabled is None else enabled
        self._bar = None
        self._stop = None
        self._thread = None
        self._drawn = False

    def _ensure(self):
        if self._bar is None and self._enabled:
            import threading

            from tqdm import tqdm

            self._bar = tqdm(total=None, file=sys.stderr, delay=self.DELAY, leave=False, unit="pt",
                             unit_scale=True, dynamic_ncols=True, desc="evaluating")
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._redraw, daemon=True)
            self._thread.start()
        return self._bar

    def _redraw(self):
        if self._stop.wait(self.DELAY):
            return
        while not self._stop.is_set():
            self._bar.refresh()
            self._drawn = True
            self._stop.wait(self.INTERVAL)

    def reading(self, path: str):
        bar = self._ensure()
        if bar is not None:
            bar.bar_format = "{desc} [{elapsed}]"
            bar.set_description_str(f"reading {path}", refresh=False)

    def __call__(self, done: int, total: int):
        bar = self._ensure()
        if bar is not None:
            bar.total = total
            bar.n = done
            bar.bar_format = None
            bar.set_description_str("evaluating", refresh=False)

    def close(self):
        if self._bar is not None:
            self._stop.set()
            self._thread.join()
            self._bar.close()
            self._bar = None
            if self._drawn:  # tqdm only clears bars it drew itself; this one was drawn by _redraw
                sys.stderr.write("\r\x1b[2K")
                sys.stderr.flush()


def run(args) -> int:
    from geoexplore.errors import EvaluationError
    from geoexplore.eval.evaluate import EvalConfig, evaluate_files, write_report

    if args.plots and not args.out:
        raise EvaluationError("--plots needs --out DIR to write the PNG files to")
    est_clouds = list(args.est_cloud)
    if est_clouds and len(est_clouds) != len(args.est):
        raise EvaluationError(
            f"--est-cloud: got {len(est_clouds)} clouds for {len(args.est)} estimates; give one per EST, in order"
        )
    if (args.gt_cloud is None) != (not est_clouds):
        raise EvaluationError("--gt-cloud and --est-cloud go together")
    if args.sample is not None and args.gt_cloud is None:
        raise EvaluationError("--sample applies to clouds: it needs --gt-cloud and --est-cloud")
    config = EvalConfig(align=args.align, n_align=args.n_align, max_diff=args.max_diff, offset=args.offset,
                        sample=args.sample, seed=args.seed, cloud_model=args.cloud_model)
    progress = _Progress()
    try:
        report = evaluate_files(args.gt, args.est, config, fmt=args.format, gt_cloud_path=args.gt_cloud,
                                est_cloud_paths=est_clouds, sort=args.sort, progress=progress,
                                on_read=progress.reading)
        text = report.to_json() if args.json else report.text_table()
        if args.out:
            progress.reading("writing " + args.out)
            write_report(report, args.out, plots=args.plots)
    finally:
        progress.close()
    sys.stdout.write(text if text.endswith("\n") else text + "\n")
    if args.out and not args.json:
        print(f"wrote {args.out}", file=sys.stderr)
    return 0
