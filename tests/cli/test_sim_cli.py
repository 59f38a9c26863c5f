"""``geoexplore sim worlds | cloud | render``: outputs, and bad input as one line + exit 1."""

import json
import subprocess
import sys

import numpy as np
import pytest

from geoexplore.cli.main import main
from geoexplore.io.images import read_image
from geoexplore.io.ply import read_ply


def run_cli(capsys, *argv):
    code = main(["sim", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_worlds_lists_names_and_sizes(capsys):
    code, out, err = run_cli(capsys, "worlds")
    assert code == 0 and not err
    assert "testworld" in out and "60 × 60 × 15" in out
    assert "room" in out and "8 × 8 × 4" in out and "maze" in out


def test_cloud_writes_ply(capsys, tmp_path):
    out_ply = tmp_path / "gt.ply"
    code, out, err = run_cli(capsys, "cloud", "--world", "room", "--n", 2000, "--seed", 4, "--out", out_ply)
    assert code == 0, err
    pts = read_ply(out_ply)
    assert pts.shape == (2000, 3)
    assert (np.abs(pts[:, :2]) <= 4 + 1e-6).all() and (pts[:, 2] >= -1e-6).all() and (pts[:, 2] <= 4 + 1e-6).all()


def test_render_writes_grey_and_depth(capsys, tmp_path):
    img, dep = tmp_path / "v.png", tmp_path / "d.png"
    code, out, err = run_cli(capsys, "render", "--world", "room", "--pose", 0, 0, 1.2, 90, "--camera", "euroc",
                             "--out", img, "--depth", dep)
    assert code == 0, err
    g = read_image(img)
    assert g.shape == (480, 752) and g.std() > 20
    import cv2

    d = cv2.imread(str(dep), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and d.shape == (480, 752)
    # looking along +y from the centre: the wall 4 m away is the farthest thing straight ahead
    assert 3000 < d[240, 376] <= 4000


@pytest.mark.parametrize(
    "argv, message",
    [
        (["render", "--world", "moon", "--pose", 0, 0, 1, 0], "unknown world 'moon'"),
        (["render", "--world", "room", "--pose", 2.6, -2.7, 0.3, 0], "inside a solid"),
        (["cloud", "--world", "room", "--n", 0], "--n must be >= 1"),
        (["cloud", "--world", "room", "--omega", 1, 1, 0, 4, 4, 4], "outside Ω"),
        (["cloud", "--world", "room", "--omega", 1, 1, 0, 0, 4, 4], "--omega"),
    ],
)
def test_bad_input_one_line_exit_1(capsys, tmp_path, argv, message):
    out_file = tmp_path / "o.png"
    code, out, err = run_cli(capsys, *argv, "--out", out_file)
    assert code == 1
    assert message in err and err.count("\n") == 1 and not out
    assert not out_file.exists()


def test_malformed_spec_and_mesh_files(capsys, tmp_path):
    spec = tmp_path / "w.yaml"
    spec.write_text("objects:\n  - {type: box, center: [0, 0, 1]}\n")
    code, _, err = run_cli(capsys, "cloud", "--world", spec, "--out", tmp_path / "c.ply")
    assert code == 1 and "objects[0].size" in err and err.count("\n") == 1
    mesh = tmp_path / "junk.obj"
    mesh.write_text("this is not an obj\n")
    code, _, err = run_cli(capsys, "cloud", "--world", mesh, "--out", tmp_path / "c.ply")
    assert code == 1 and "junk.obj" in err and err.count("\n") == 1
    assert not (tmp_path / "c.ply").exists()


def test_user_spec_world_renders(capsys, tmp_path):
    spec = tmp_path / "mine.json"
    spec.write_text(json.dumps({
        "name": "mine",
        "omega": {"lo": [-5, -5, 0], "hi": [5, 5, 3]},
        "objects": [{"type": "plane", "z": 0, "lo": [-10, -10], "hi": [10, 10]},
                    {"type": "box", "center": [3, 0, 1], "size": [1, 4, 2], "texture": "brick"}],
    }))
    code, out, err = run_cli(capsys, "render", "--world", spec, "--pose", 0, 0, 1, 0, "--out", tmp_path / "m.png")
    assert code == 0, err
    assert read_image(tmp_path / "m.png").std() > 20


def test_subprocess_error_has_no_traceback():
    p = subprocess.run([sys.executable, "-m", "geoexplore", "sim", "render", "--world", "nowhere",
                        "--pose", "0", "0", "1", "0", "--out", "/nonexistent/x.png"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert p.stderr.strip().startswith("geoexplore sim: error: unknown world 'nowhere'")
