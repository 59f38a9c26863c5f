"""PLY: binary/ASCII round trips, foreign writers (trimesh), big endian, bad input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from geoexplore.errors import InputFormatError
from geoexplore.io import read_ply, write_ply


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("with_colors", [False, True])
def test_round_trip(tmp_path, binary, with_colors):
    rng = np.random.default_rng(1)
    pts = rng.normal(scale=100, size=(500, 3))
    colors = rng.integers(0, 256, size=(500, 3), dtype=np.uint8) if with_colors else None
    p = write_ply(tmp_path / "sub" / "c.ply", pts, colors=colors, binary=binary)
    back = read_ply(p)
    assert back.dtype == np.float64 and back.shape == (500, 3)
    np.testing.assert_array_equal(back, pts)  # doubles, repr in ASCII: exact
    assert not list(p.parent.glob(".*tmp"))


def test_written_files_read_by_trimesh(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    pts = np.random.default_rng(2).normal(size=(50, 3))
    cols = np.random.default_rng(3).random((50, 3))  # floats in [0, 1] are scaled to uchar
    for binary in (True, False):
        p = write_ply(tmp_path / f"c{binary}.ply", pts, colors=cols, binary=binary)
        cloud = trimesh.load(p)
        np.testing.assert_allclose(cloud.vertices, pts)
        np.testing.assert_array_equal(cloud.colors[:, :3], np.rint(cols * 255).astype(np.uint8))


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_reads_trimesh_mesh_with_faces(tmp_path, encoding):
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.creation.icosphere(subdivisions=2)
    p = tmp_path / "m.ply"
    p.write_bytes(mesh.export(file_type="ply", encoding=encoding))  # float32 vertices, then a face list
    np.testing.assert_allclose(read_ply(p), mesh.vertices, atol=1e-6)


def _ply(fmt, props, n, body: bytes, extra_elements=""):
    head = f"ply\nformat {fmt} 1.0\ncomment test\n{extra_elements}element vertex {n}\n"
    head += "".join(f"property {t} {name}\n" for t, name in props) + "end_header\n"
    return head.encode() + body


def test_big_endian_float_with_extra_properties_and_leading_element(tmp_path):
    pts = np.arange(12, dtype=np.float64).reshape(4, 3) * 0.5
    rec = np.zeros(4, dtype=[("nx", ">f4"), ("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("i", ">u2")])
    rec["x"], rec["y"], rec["z"] = pts.T
    lead = np.zeros(2, dtype=[("a", ">i4"), ("b", ">f8")])  # a fixed-size element before vertex
    data = _ply("binary_big_endian", [("float", "nx"), ("float", "x"), ("float", "y"), ("float", "z"),
                                      ("ushort", "i")], 4, lead.tobytes() + rec.tobytes(),
                extra_elements="element camera 2\nproperty int a\nproperty double b\n")
    (tmp_path / "be.ply").write_bytes(data)
    np.testing.assert_array_equal(read_ply(tmp_path / "be.ply"), pts)


def test_ascii_with_other_columns(tmp_path):
    body = b"9 1 2 3 255\n9 4 5 6 0\n"
    (tmp_path / "a.ply").write_bytes(_ply("ascii", [("int", "id"), ("float", "x"), ("float", "y"), ("float", "z"),
                                                    ("uchar", "red")], 2, body))
    np.testing.assert_array_equal(read_ply(tmp_path / "a.ply"), [[1, 2, 3], [4, 5, 6]])


def test_million_points_binary_is_fast(tmp_path):
    import time

    pts = np.random.default_rng(0).normal(size=(1_000_000, 3))
    p = write_ply(tmp_path / "big.ply", pts)
    t0 = time.perf_counter()
    back = read_ply(p)
    elapsed = time.perf_counter() - t0
    np.testing.assert_array_equal(back, pts)
    assert elapsed < 1.0, f"reading 1M points took {elapsed:.2f} s"  # ~0.05 s measured; generous for a busy box


@pytest.mark.parametrize(
    "data, pattern",
    [
        (b"", r"not a PLY file"),
        (b"hello\n", r"not a PLY file"),
        (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n", r"no end_header"),
        (b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
         b"end_header\n", r"PLY has no vertices"),
        (b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n3 0 1 2\n",
         r"PLY has no vertices"),
        (b"ply\nformat binary_middle_endian 1.0\nend_header\n", r"header line 2: unknown format"),
        (b"ply\nelement vertex 1\nproperty float x\nend_header\n", r"no format line"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
         r"vertex element has no z property"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n", r"cannot read property"),
        (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
         b"end_header\n1 2 3\n4 5 6\n", r"PLY truncated: header says 3 vertices, data holds 2"),
        (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
         b"end_header\n1 2 3\n4 5\n", r"PLY vertex 1: expected 3 values, got 2"),
        (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
         b"end_header\n1 2 3\n4 nan 6\n", r"PLY vertex 1 has a non-finite coordinate"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty double x\nproperty double y\n"
         b"property double z\nend_header\n" + np.zeros(7).tobytes(),
         r"PLY truncated: header says 5 vertices, data holds 2"),
    ],
)
def test_bad_input(tmp_path, data, pattern):
    p = tmp_path / "bad.ply"
    p.write_bytes(data)
    with pytest.raises(InputFormatError, match=pattern) as info:
        read_ply(p)
    assert str(p) in str(info.value) and "\n" not in str(info.value)


def test_missing_file_and_bad_arguments(tmp_path):
    with pytest.raises(InputFormatError, match="no such file"):
        read_ply(tmp_path / "none.ply")
    with pytest.raises(ValueError, match=r"points must be \(n, 3\), got \(4, 2\)"):
        write_ply(tmp_path / "x.ply", np.zeros((4, 2)))
    with pytest.raises(InputFormatError, match=r"colors must be \(4, 3\)"):
        write_ply(tmp_path / "x.ply", np.zeros((4, 3)), colors=np.zeros((3, 3)))
    assert not (tmp_path / "x.ply").exists()


@pytest.mark.parametrize("order, typ, code", [(">", "double", "f8"), (">", "float", "f4"), ("<", "float", "f4"),
                                              ("<", "int", "i4")])
def test_plain_xyz_fast_path_any_order_and_type(tmp_path, order, typ, code):
    pts = np.arange(30).reshape(10, 3).astype(np.float64) - 7.0
    fmt = "binary_big_endian" if order == ">" else "binary_little_endian"
    data = _ply(fmt, [(typ, "x"), (typ, "y"), (typ, "z")], 10, pts.astype(order + code).tobytes())
    (tmp_path / "p.ply").write_bytes(data)
    back = read_ply(tmp_path / "p.ply")
    assert back.dtype == np.float64 and back.flags.c_contiguous
    np.testing.assert_array_equal(back, pts)


@settings(max_examples=30, deadline=None)
@given(pts=arrays(np.float64, st.tuples(st.integers(1, 40), st.just(3)),
                  elements=st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False)),
       binary=st.booleans())
def test_round_trip_property(tmp_path_factory, pts, binary):
    p = write_ply(tmp_path_factory.mktemp("ply") / "c.ply", pts, binary=binary)
    np.testing.assert_array_equal(read_ply(p), pts)  # includes sums that overflow to inf
