"""Speed from timing.csv (thesis Table 3) and the methods x runs tables (Tables 2 and 3)."""

import csv
import io

import numpy as np
import pytest

from geoexplore.errors import EvaluationError, InputFormatError
from geoexplore.eval.speed import parse_timing_log, read_timing_log, speed_stats
from geoexplore.eval.tables import RunRecord, summarize_runs, to_csv, to_markdown

LOG = """frame,timestamp,ms,state,keyframe
0,0.00,50.0,not_initialized,0
1,0.05,60.0,not_initialized,0
2,0.10,100.0,ok,1
3,0.15,20.0,ok,0
4,0.20,30.0,lost,0
5,0.25,50.0,relocalized,1
"""


def test_speed_excludes_initialisation(tmp_path):
    p = tmp_path / "timing.csv"
    p.write_text(LOG)
    s = speed_stats(read_timing_log(p))
    assert s.n_init_frames == 2 and s.init_time_s == pytest.approx(0.11)
    assert s.total_time_s == pytest.approx(0.2)
    assert s.fps == pytest.approx(4 / 0.2)
    assert (s.n_frames, s.n_tracked, s.n_lost, s.n_keyframes) == (6, 3, 1, 2)


def test_never_initialised():
    log = parse_timing_log("frame,timestamp,ms,state,keyframe\n0,0,5,not_initialized,0\n")
    with pytest.raises(EvaluationError, match="no frame reached state 'ok'"):
        speed_stats(log)


@pytest.mark.parametrize("text,match", [
    ("", "no timing rows"),
    ("frame,stamp,ms\n", "line 1: expected header"),
    ("frame,timestamp,ms,state,keyframe\n0,0,5,ok\n", "line 2: expected 5 columns"),
    ("frame,timestamp,ms,state,keyframe\n0,0,5,ok,0\n1,0.1,x,ok,0\n", "line 3"),
    ("frame,timestamp,ms,state,keyframe\n0,0,5,flying,0\n", "state must be one of"),
    ("frame,timestamp,ms,state,keyframe\n0,0,nan,ok,0\n", "finite"),
    ("frame,timestamp,ms,state,keyframe\n0,0,5,ok,2\n", "keyframe must be 0 or 1"),
])
def test_bad_timing_logs(text, match):
    with pytest.raises(InputFormatError, match=match):
        parse_timing_log(text, "t.csv")


def test_median_over_runs_and_formats():
    recs = [RunRecord("room", "orb", "1", 0.05, 1000, 0.04, 10.0, 30.0),
            RunRecord("room", "orb", "2", 0.07, 3000, 0.06, 12.0, 25.0),
            RunRecord("room", "orb", "3", 0.06, 2000, 0.05, 11.0, 27.0),
            RunRecord("room", "dso", "1", 0.2, None, None, None, None),
            RunRecord("maze", "orb", "1", 0.1)]
    rows = summarize_runs(recs)
    assert [(r["sequence"], r["method"], r["runs"]) for r in rows] == [("room", "orb", 3), ("room", "dso", 1),
                                                                        ("maze", "orb", 1)]
    orb = rows[0]
    assert (orb["ape_rmse"], orb["n_points"], orb["cloud_median"], orb["time_s"], orb["fps"]) == (
        0.06, 2000, 0.05, 11.0, 27.0)
    assert rows[1]["n_points"] is None
    md = to_markdown(rows)
    assert md.splitlines()[0].startswith("| sequence | method | runs | APE RMSE [m] | points |")
    assert "| room | dso | 1 | 0.2000 | – |" in md
    table = list(csv.reader(io.StringIO(to_csv(rows))))
    assert table[0] == ["sequence", "method", "runs", "ape_rmse", "n_points", "cloud_median", "time_s", "fps"]
    assert table[2][4] == "" and float(table[1][3]) == 0.06
    assert np.isclose(float(table[1][7]), 27.0)
    with pytest.raises(EvaluationError):
        summarize_runs([])
