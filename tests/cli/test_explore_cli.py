"""``geoexplore explore``: bad input gives one clear line and exit 1; a short oracle run writes its report."""

import json

import pytest

from geoexplore.cli.main import main


def _err_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_unknown_world(capsys, tmp_path):
    assert main(["explore", "--world", "atlantis", "--out", str(tmp_path / "o")]) == 1
    line = _err_line(capsys)
    assert line.startswith("geoexplore explore: error:") and "unknown world 'atlantis'" in line


def test_missing_world_file(capsys, tmp_path):
    assert main(["explore", "--world", str(tmp_path / "nope.json"), "--out", str(tmp_path / "o")]) == 1
    assert "world spec file not found" in _err_line(capsys)


def test_start_outside_omega(capsys, tmp_path):
    spec = {"name": "outside", "omega": {"lo": [-3, -3, 0], "hi": [3, 3, 3]}, "start": {"position": [9, 0, 1]},
            "objects": [{"type": "plane", "z": 0.0, "lo": [-10, -10], "hi": [10, 10], "texture": "grass"}]}
    f = tmp_path / "outside.json"
    f.write_text(json.dumps(spec))
    assert main(["explore", "--world", str(f), "--mode", "oracle", "--out", str(tmp_path / "o")]) == 1
    assert "outside Ω" in _err_line(capsys)


def test_real_life_needs_slam_mode(capsys, tmp_path):
    assert main(["explore", "--mode", "oracle", "--real-life", "--out", str(tmp_path / "o")]) == 1
    assert "--real-life needs --mode slam" in _err_line(capsys)


@pytest.mark.parametrize("args, what", [(["--max-time", "-1"], "--max-time"), (["--seed", "-2"], "--seed")])
def test_bad_numbers(capsys, tmp_path, args, what):
    assert main(["explore", "--mode", "oracle", "--out", str(tmp_path / "o"), *args]) == 1
    assert what in _err_line(capsys)


def test_existing_out_dir_is_refused(capsys, tmp_path):
    (tmp_path / "o").mkdir()
    assert main(["explore", "--mode", "oracle", "--out", str(tmp_path / "o")]) == 1
    assert "--overwrite" in _err_line(capsys)


def test_short_oracle_run(capsys, tmp_path):
    out = tmp_path / "run"
    assert main(["explore", "--mode", "oracle", "--max-time", "1", "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert f"report: {out / 'report.json'}" in text and "coverage" in text
    d = json.loads((out / "report.json").read_text())
    assert d["terminated"] == "timeout" and d["mode"] == "oracle" and d["world"] == "room"
