"""Tests of slicer.mesh: STL/OBJ files on disk, repair, placement, building, the demo part."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from slicer.errors import UserError
from slicer.mesh import (
    Mesh,
    box_mesh,
    demo_mesh,
    extrude_polygon,
    load_mesh,
    place_on_bed,
    repair,
    transform,
    write_stl,
)

# --------------------------------------------------------------------------
# helpers


def unindexed(mesh: Mesh) -> Mesh:
    """Every triangle with its own three vertices, as an STL file holds them."""
    return Mesh(mesh.vertices[mesh.faces].reshape(-1, 3), np.arange(3 * len(mesh.faces)).reshape(-1, 3))


def fine_box(n: int, size: float = 10.0, height: float = 10.0) -> Mesh:
    """A box whose walls are n quads along each side."""
    return extrude_polygon(shapely.box(0, 0, size, size).segmentize(size / n), height)


def edge_counts(mesh: Mesh) -> np.ndarray:
    f = mesh.faces
    a, b = f.ravel(), f[:, [1, 2, 0]].ravel()
    _, counts = np.unique(np.minimum(a, b) * len(mesh.vertices) + np.maximum(a, b), return_counts=True)
    return counts


def assert_closed_outward(mesh: Mesh) -> None:
    assert np.all(edge_counts(mesh) == 2)
    f = mesh.faces
    directed = f.ravel() * len(mesh.vertices) + f[:, [1, 2, 0]].ravel()
    assert len(np.unique(directed)) == len(directed)        # neighbours run shared edges opposite ways
    assert mesh.volume() > 0


def user_error(match: str, fn, *args, **kw) -> str:
    with pytest.raises(UserError, match=match) as info:
        fn(*args, **kw)
    message = str(info.value)
    assert "\n" not in message
    return message


CUBE_OBJ = """# unit cube, quads, mixed index forms
o cube
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0 0 1
v 1 0 1
v 1 1 1 0.5 0.5 0.5
v 0 1 1
vt 0 0
vn 0 0 1
f -8/1/1 -5/1/1 -6/1/1 -7/1/1
f 5//1 6//1 7//1 8//1
f 1/1 2/1 6/1 5/1
f -6 -5 -1 -2
f 1 5 8 4
f 2 3 7 6
"""

TETRA_ASCII = """solid  tetra
facet normal 0 0 -1
 outer loop
  vertex 0 0 0
  vertex 0 1 0
  vertex 1 0 0
 endloop
endfacet
FACET NORMAL 0 -1 0
 OUTER LOOP
  VERTEX 0 0 0
  VERTEX 1 0 0
  VERTEX 0 0 1
 ENDLOOP
ENDFACET
facet normal -1 0 0
	outer loop
	vertex 0.0 0.0 0.0   vertex 0e0 0 1.0
	vertex 0 1 0
	endloop
endfacet
facet normal 0.577 0.577 0.577
 outer loop
  vertex 1 0 0
  vertex 0 1 0
  vertex 0 0 1
 endloop
endfacet
endsolid tetra
"""

# --------------------------------------------------------------------------
# files


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("make", [lambda: box_mesh((3, 4, 5), (-1, 2, 0.5)),
                                  lambda: extrude_polygon(shapely.Point(2, 1).buffer(4).difference(
                                      shapely.box(1, 0, 3, 2)), 2.5, -1.0)])
def test_stl_round_trip(tmp_path, binary, make):
    mesh = make()
    path = tmp_path / "part.stl"
    write_stl(path, mesh, binary=binary)
    loaded = load_mesh(path)
    assert loaded.name == "part.stl"
    assert loaded.repairs == (f"merged {3 * len(mesh.faces) - len(mesh.vertices)} duplicate vertices",)
    assert len(loaded.faces) == len(mesh.faces) and len(loaded.vertices) == len(mesh.vertices)
    tol = 1e-5 if binary else 1e-12                 # binary STL holds float32
    assert loaded.volume() == pytest.approx(mesh.volume(), rel=tol)
    np.testing.assert_allclose(loaded.bounds, mesh.bounds, atol=tol)
    assert_closed_outward(loaded)
    head = path.read_bytes()[:5]
    assert (head == b"solid") != binary
    assert [p.name for p in tmp_path.iterdir()] == ["part.stl"]     # no temporary file left


def test_hand_written_ascii_stl(tmp_path):
    path = tmp_path / "tetra.stl"
    path.write_text(TETRA_ASCII)
    mesh = load_mesh(path)
    assert len(mesh.vertices) == 4 and len(mesh.faces) == 4
    assert mesh.volume() == pytest.approx(1 / 6)
    assert_closed_outward(mesh)


def test_ascii_stl_with_a_byte_order_mark_and_any_words_in_its_name(tmp_path):
    """A UTF-8 byte order mark before 'solid' (some Windows tools write one), and a solid's name
    that holds STL words ("vertex 1 2 3"), as PrusaSlicer reads them (once a corrupt binary STL, and
    a count of vertices off by one)."""
    path = tmp_path / "named.stl"
    text = TETRA_ASCII.replace("solid", "solid part vertex 1 2 3 facet", 1)
    text = text[:text.rindex("endsolid")] + "endsolid part vertex 4 5 6\n"
    path.write_bytes(b"\xef\xbb\xbf" + text.encode())
    mesh = load_mesh(path)
    assert len(mesh.faces) == 4 and mesh.volume() == pytest.approx(1 / 6)


def test_a_device_or_pipe_is_not_read_as_a_mesh():
    """/dev/zero would be read until memory runs out: a file that is not a regular one is refused
    before it is read (here /dev/null, which would read as an empty file)."""
    assert "not a regular file" in user_error("/dev/null", load_mesh, "/dev/null")


def test_binary_stl_whose_header_starts_with_solid(tmp_path):
    path = tmp_path / "solid.stl"
    write_stl(path, box_mesh((2, 2, 2)))
    data = bytearray(path.read_bytes())
    data[:80] = b"solid exported by a CAD tool".ljust(80, b" ")
    path.write_bytes(bytes(data))
    assert load_mesh(path).volume() == pytest.approx(8)


def test_obj_with_quads_and_negative_indices(tmp_path):
    path = tmp_path / "cube.obj"
    path.write_text(CUBE_OBJ)
    mesh = load_mesh(path)
    assert len(mesh.vertices) == 8 and len(mesh.faces) == 12
    assert mesh.volume() == pytest.approx(1)
    assert_closed_outward(mesh)
    assert mesh.repairs == ()


def test_obj_line_continuations_and_trailing_comments(tmp_path):
    """A backslash at a line's end goes on in the next line, and '#' starts a comment anywhere."""
    lines = CUBE_OBJ.splitlines()
    faces = [i for i, line in enumerate(lines) if line.startswith("f ")]
    head, tail = lines[faces[0]].rsplit(" ", 1)
    lines[faces[0]] = f"{head} \\\n   {tail}   # the first face, continued"
    lines[faces[1]] += "  # a comment after a face"
    path = tmp_path / "cube.obj"
    path.write_text("\n".join(lines).replace("\n", "\r\n", 3) + "\n")
    mesh = load_mesh(path)
    assert len(mesh.faces) == 12 and mesh.volume() == pytest.approx(1)
    assert mesh.repairs == ()


def test_format_detected_by_content(tmp_path):
    obj = tmp_path / "cube.mesh"
    obj.write_text(CUBE_OBJ.replace("# unit cube, quads, mixed index forms\n", ""))
    assert load_mesh(obj).volume() == pytest.approx(1)
    stl = tmp_path / "tetra.model"
    stl.write_text(TETRA_ASCII)
    assert load_mesh(stl).volume() == pytest.approx(1 / 6)


def binary_stl_bytes(triangles: np.ndarray, count: int | None = None) -> bytes:
    tri = np.asarray(triangles, dtype="<f4").reshape(-1, 9)
    records = np.zeros((len(tri), 12), dtype="<f4")
    records[:, 3:] = tri
    body = b"".join(r.tobytes() + b"\0\0" for r in records)
    return b"\0" * 80 + np.uint32(len(tri) if count is None else count).tobytes() + body


@pytest.mark.parametrize("name, content, match", [
    ("empty.stl", b"", "the file is empty"),
    ("garbage.stl", bytes(range(256)) * 3, "truncated or corrupt binary STL"),
    ("short.stl", b"\x01\x02\x03", "too short for an STL"),
    ("cut.stl", None, "header announces 12 triangles"),
    ("nan.stl", binary_stl_bytes([[0, 0, 0, 1, 0, 0, float("nan"), 1, 0]]), "1 vertices have NaN or infinite"),
    ("inf.stl", binary_stl_bytes([[0, 0, 0, 1, 0, 0, 0, float("inf"), 0]]), "NaN or infinite"),
    ("none.stl", binary_stl_bytes(np.zeros((0, 9))), "holds no triangles"),
    ("cut-ascii.stl", TETRA_ASCII[:200].encode(), "truncated ASCII STL"),
    ("three.stl", TETRA_ASCII.replace("  vertex 0 0 1\n", "", 1).encode(), "4 facets but 11 vertices"),
    ("word.stl", TETRA_ASCII.replace("vertex 0 1 0", "vertex 0 one 0", 1).encode(), "not a number"),
    ("points.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "holds no triangles"),
    ("bad.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n",
     "line 4: 'f 1 2 4': a face needs at least 3 vertices among the 3 "),
    ("back.obj", b"v 0 0 0\nv 1 0 0\nf -1 -2 -3\nv 0 1 0\n", "line 3: 'f -1 -2 -3'"),
    ("zero.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "line 4"),
    ("word.obj", b"v 0 0 zero\n", "line 1: 'v 0 0 zero': cannot read it"),
    ("short.obj", b"v 0 0 0\nv 0 1\n", "line 2: 'v 0 1': cannot read it"),
    ("two.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "line 4: 'f 1 2': a face needs at least 3"),
    ("letters.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n\nf 1 a 2\n", "line 5: 'f 1 a 2': cannot read it"),
    ("notes.txt", b"just some notes\n", "unknown mesh format"),
    ("notes.stl", b"just some notes, " * 20, "text that is not an ASCII STL file"),
    ("packed.stl", b"\x1f\x8b\x08" + bytes(200), "gzip-compressed"),
    ("mesh.stl", b"# obj\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n" * 8, "a Wavefront OBJ file named .stl"),
])
def test_bad_files_are_refused(tmp_path, name, content, match):
    path = tmp_path / name
    if content is None:
        write_stl(path, box_mesh())
        content = path.read_bytes()[:-10]
    path.write_bytes(content)
    assert str(path) in user_error(match, load_mesh, path)


@pytest.mark.parametrize("count", [0, 100, 10])
def test_a_binary_stl_whose_header_count_is_wrong_is_read_by_its_size(tmp_path, capsys, count):
    """admesh (PrusaSlicer's stl_open) counts a binary STL's facets from its size when that is 84 bytes
    and whole 50-byte records, whatever the header says (streaming writers leave 0 there): so does
    load_mesh, with a note; bytes past the last whole record are still refused."""
    from slicer.cli import main

    path = tmp_path / "count.stl"
    write_stl(path, box_mesh((2, 3, 4)))
    data = bytearray(path.read_bytes())
    data[80:84] = np.uint32(count).tobytes()
    path.write_bytes(bytes(data))
    mesh = load_mesh(path)
    note = f"its binary STL header announced {count} triangles: read the 12 that the file holds"
    assert mesh.volume() == pytest.approx(24) and len(mesh.faces) == 12 and mesh.repairs[0] == note
    assert main(["slice", str(path), "--foam", "none", "-o", str(tmp_path / "count.gcode")]) == 0
    assert f"foamslicer: count.stl: repaired: {note}\n" in capsys.readouterr().err
    path.write_bytes(bytes(data) + b"\0\0")
    assert "truncated or corrupt binary STL" in user_error("header announces", load_mesh, path)


def test_text_files_of_a_binary_stls_size_are_read_as_text(tmp_path):
    """An ASCII STL or an OBJ file of 84 + 50 n bytes is not taken for a binary STL by its size."""
    stl, obj = tmp_path / "tetra.stl", tmp_path / "cube.obj"
    for path, text in ((stl, TETRA_ASCII), (obj, CUBE_OBJ)):
        path.write_text(text + " " * ((84 - len(text)) % 50))
        assert (path.stat().st_size - 84) % 50 == 0
    assert load_mesh(stl).volume() == pytest.approx(1 / 6) and load_mesh(obj).volume() == pytest.approx(1)


def test_missing_file_and_folder(tmp_path):
    assert "no such file" in user_error(str(tmp_path), load_mesh, tmp_path / "nope.stl")
    user_error("is a folder", load_mesh, tmp_path)


def test_write_into_missing_folder_leaves_nothing(tmp_path):
    user_error("does not exist", write_stl, tmp_path / "no" / "part.stl", box_mesh())
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------
# repair


def test_unindexed_cube_merges_to_8_vertices():
    mesh = repair(unindexed(box_mesh((2, 3, 4))))
    assert len(mesh.vertices) == 8 and len(mesh.faces) == 12
    assert mesh.repairs == ("merged 28 duplicate vertices",)
    assert mesh.volume() == pytest.approx(24)


def test_near_duplicates_merge_but_distinct_points_do_not():
    soup = unindexed(box_mesh((10, 10, 10)))
    jitter = np.random.default_rng(1).uniform(-1e-12, 1e-12, soup.vertices.shape)
    mesh = repair(Mesh(soup.vertices + jitter, soup.faces))
    assert len(mesh.vertices) == 8
    small = repair(unindexed(box_mesh((1e-4, 1e-4, 1e-4))))       # tolerance follows the part's size
    assert len(small.vertices) == 8 and small.volume() == pytest.approx(1e-12)


def test_clean_mesh_is_unchanged():
    mesh = extrude_polygon(shapely.Point(0, 0).buffer(5), 3.0)
    fixed = repair(mesh)
    assert fixed.repairs == ()
    np.testing.assert_array_equal(fixed.vertices, mesh.vertices)
    np.testing.assert_array_equal(fixed.faces, mesh.faces)


def test_flipped_faces_are_reoriented():
    box = box_mesh((2, 3, 4))
    faces = box.faces.copy()
    faces[::3] = faces[::3, ::-1]
    mesh = repair(Mesh(box.vertices, faces))
    assert mesh.repairs == ("re-oriented 4 faces",)
    assert mesh.volume() == pytest.approx(24)
    assert_closed_outward(mesh)
    inside_out = repair(Mesh(box.vertices, box.faces[:, ::-1]))
    assert inside_out.repairs == ("re-oriented 12 faces",)
    assert inside_out.volume() == pytest.approx(24)


def test_shells_are_numbered_alike_whether_or_not_faces_need_turning():
    """_orient's shortcut for consistent meshes (no walk) numbers the shells as the walk does, by
    their first face: three boxes, listed out of order, with and without one face turned."""
    from slicer.mesh import _orient

    boxes = [box_mesh((1, 1, 1), (5 * i, 0, 0)) for i in range(3)]
    order = [2, 0, 1]
    v = np.vstack([b.vertices for b in boxes])
    f = np.vstack([boxes[i].faces + 8 * i for i in order])
    f = f[np.random.default_rng(0).permutation(len(f))]
    flip, comp = _orient("boxes", f, len(v))
    assert not flip.any() and sorted(set(comp.tolist())) == [0, 1, 2]
    turned = f.copy()
    turned[7] = turned[7, ::-1]
    flip2, comp2 = _orient("boxes", turned, len(v))
    assert flip2.sum() in (1, 11) and np.array_equal(comp2, comp)
    # Each shell is one box, numbered in the order of its first face.
    box_of = (f // 8)[:, 0]
    assert all(len(set(box_of[comp == c].tolist())) == 1 for c in range(3))
    firsts = np.sort(np.unique(box_of, return_index=True)[1])     # each box's first face, in file order
    assert comp[firsts].tolist() == [0, 1, 2]


def test_cavity_keeps_inward_faces():
    outer = box_mesh((10, 10, 10))
    inner = box_mesh((4, 4, 4), (3, 3, 3))
    cavity_in = Mesh(np.vstack([outer.vertices, inner.vertices]),
                     np.vstack([outer.faces, inner.faces[:, ::-1] + 8]))
    assert repair(cavity_in).repairs == ()
    assert repair(cavity_in).volume() == pytest.approx(1000 - 64)
    cavity_out = Mesh(cavity_in.vertices, np.vstack([outer.faces, inner.faces + 8]))
    fixed = repair(cavity_out)
    assert fixed.repairs == ("re-oriented 12 faces",)
    assert fixed.volume() == pytest.approx(1000 - 64)
    two_parts = Mesh(np.vstack([outer.vertices, inner.vertices + 20]), np.vstack([outer.faces, inner.faces + 8]))
    assert repair(two_parts).volume() == pytest.approx(1000 + 64)


@pytest.mark.parametrize("second", [((10, 6, 6), (-5, 2, 2)), ((10, 10, 10), (5, 0, 0)), ((6, 6, 6), (7, 7, 7)),
                                    ((10, 4, 4), (-3, 3, 3))])
@pytest.mark.parametrize("flip", [False, True])
def test_boxes_put_through_one_another_are_their_union(second, flip):
    """Two shells that overlap, each outward (or each turned inside out), are two solids whose
    sections are their union, however the second pokes out of the first; the first face's centroid of
    the second box lying inside the first once made it a cavity (the part less their overlap). A shell
    wholly inside another stays a cavity (test_cavity_keeps_inward_faces)."""
    from slicer.layers import cross_section

    a, b = box_mesh((10, 10, 10)), box_mesh(*second)
    faces = np.vstack([a.faces, b.faces + 8])
    fixed = repair(Mesh(np.vstack([a.vertices, b.vertices]), faces[:, ::-1] if flip else faces))
    union = shapely.union(shapely.box(0, 0, 10, 10), shapely.box(second[1][0], second[1][1],
                                                                  second[1][0] + second[0][0],
                                                                  second[1][1] + second[0][1]))
    z = second[1][2] + second[0][2] / 4
    section = cross_section(fixed, z)
    assert section.symmetric_difference(union).area < 1e-9 and section.area == pytest.approx(union.area)


def test_missing_triangle_is_filled():
    box = box_mesh((2, 3, 4))
    mesh = repair(unindexed(Mesh(box.vertices, box.faces[1:])))
    assert "filled 1 hole with 1 triangle" in mesh.repairs
    assert len(mesh.faces) == 12
    assert mesh.volume() == pytest.approx(24)
    assert_closed_outward(mesh)


def test_large_hole_is_refused_unless_allowed():
    box = fine_box(40)
    side = np.all(box.vertices[box.faces][:, :, 0] == 0, axis=1)
    assert np.count_nonzero(side) == 80
    open_box = Mesh(box.vertices, box.faces[~side], name="open.stl")
    message = user_error("not closed", repair, open_box)
    assert message.startswith("open.stl: ") and "82 open edges remain" in message
    closed = repair(open_box, hole_edges=100)
    assert closed.repairs == ("filled 1 hole with 80 triangles",)
    assert closed.volume() == pytest.approx(1000)
    assert_closed_outward(closed)


def test_several_holes_and_a_concave_one():
    star = shapely.Polygon([(math.cos(a) * r, math.sin(a) * r) for a, r in
                            zip(np.linspace(0, 2 * math.pi, 16, endpoint=False), [5, 2] * 8)])
    prism = extrude_polygon(star, 4.0)
    top = np.all(prism.vertices[prism.faces][:, :, 2] == 4.0, axis=1)
    assert np.count_nonzero(top) == 14
    mesh = repair(Mesh(prism.vertices, prism.faces[~top]))
    assert mesh.repairs == ("filled 1 hole with 14 triangles",)
    assert mesh.volume() == pytest.approx(star.area * 4.0)
    box = box_mesh()
    two = repair(Mesh(box.vertices, box.faces[[0, 1, 2, 3, 4, 6, 7, 8, 9, 10]]))
    assert two.repairs == ("filled 2 holes with 2 triangles",)
    assert two.volume() == pytest.approx(1)


def test_duplicate_and_back_to_back_faces():
    box = box_mesh((2, 2, 2))
    doubled = repair(Mesh(box.vertices, np.vstack([box.faces, box.faces[:3]])))
    assert doubled.repairs == ("dropped 3 duplicate or back-to-back faces",)
    assert len(doubled.faces) == 12
    # two boxes stacked on a shared face: the face's two copies cancel and one solid remains
    stack = repair(unindexed(Mesh(np.vstack([box.vertices, box.vertices + [0, 0, 2]]),
                                  np.vstack([box.faces, box.faces + 8]))))
    assert "dropped 4 duplicate or back-to-back faces" in stack.repairs
    assert stack.volume() == pytest.approx(16)
    assert_closed_outward(stack)


def test_degenerate_faces_are_dropped():
    box = box_mesh((2, 2, 2))
    sliver = Mesh(np.vstack([box.vertices, box.vertices[0] + 1e-13]), np.vstack([box.faces, [[0, 8, 1]]]))
    fixed = repair(sliver)
    assert "dropped 1 degenerate faces" in fixed.repairs and "merged 1 duplicate vertices" in fixed.repairs
    assert len(fixed.faces) == 12 and len(fixed.vertices) == 8


def test_non_manifold_edge_is_refused():
    a, b = box_mesh(), box_mesh(origin=(1, 1, 0))             # two cubes touching along one edge
    both = unindexed(Mesh(np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, b.faces + 8])))
    both = Mesh(both.vertices, both.faces, name="touch.stl")
    message = user_error("not manifold", repair, both)
    assert message.startswith("touch.stl: ") and "1 edges are shared by 3 or more faces" in message


def test_mobius_strip_cannot_be_oriented():
    n = 12
    t = np.linspace(0, 2 * math.pi, n, endpoint=False)
    verts = []
    for s in (-1, 1):
        w = 0.3 * s
        verts.append(np.column_stack([(1 + w * np.cos(t / 2)) * np.cos(t), (1 + w * np.cos(t / 2)) * np.sin(t),
                                      w * np.sin(t / 2)]))
    v = np.vstack(verts)
    faces = []
    for i in range(n):
        j = (i + 1) % n
        a, b = i, i + n
        c, d = (j, j + n) if j else (n, 0)                  # the half twist joins the ends swapped
        faces += [[a, c, b], [b, c, d]]
    user_error("cannot be oriented", repair, Mesh(v, faces))


def test_empty_after_dropping_degenerate_faces():
    user_error(r"the mesh is flat \(no volume\): no faces are left", repair, Mesh([[0, 0, 0], [1, 0, 0]], [[0, 1, 1]]))


def test_a_flat_mesh_is_flat_not_non_manifold(tmp_path, monkeypatch):
    """Two triangles making a square (a surface, no solid): flat, as a box of no height is, not "not
    manifold" (hole filling once closed the open square into a pillow of no volume, its diagonal an
    edge of 4 faces); named by its path as given, as the parse errors name it. A square tilted in
    space, and one with a hole, are flat too; a box 0.01 mm thick is not."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "m").mkdir()
    square = np.array([[[0, 0, 0], [10, 0, 0], [10, 10, 0]], [[0, 0, 0], [10, 10, 0], [0, 10, 0]]], dtype=float)
    write_stl("m/flat.stl", Mesh(square.reshape(-1, 3), np.arange(6).reshape(-1, 3)))
    message = user_error(r"the mesh is flat \(no volume\)", load_mesh, "m/flat.stl")
    assert message.startswith("m/flat.stl: "), message
    tilted = transform(box_mesh((10, 10, 10)), rotate=(30, 40, 10)).vertices[[0, 1, 3, 2]]     # a face of it
    user_error("the mesh is flat", repair, Mesh(tilted, [[0, 1, 2], [0, 2, 3]]))
    frame = extrude_polygon(shapely.box(0, 0, 10, 10).difference(shapely.box(3, 3, 6, 6)), 1.0)
    bottom = frame.faces[np.all(frame.vertices[frame.faces][:, :, 2] == 0, axis=1)]
    user_error("the mesh is flat", repair, Mesh(frame.vertices, bottom))
    assert repair(box_mesh((10, 10, 0.01))).volume() == pytest.approx(1.0)


def test_repair_errors_name_the_path_as_given(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "m").mkdir()
    write_stl("m/ok.stl", box_mesh())
    a, b = box_mesh(), box_mesh(origin=(1, 1, 0))             # two cubes touching along one edge
    write_stl("m/touch.stl", unindexed(Mesh(np.vstack([a.vertices, b.vertices]), np.vstack([a.faces, b.faces + 8]))))
    assert user_error("not manifold", load_mesh, "m/touch.stl").startswith("m/touch.stl: ")
    assert load_mesh("m/ok.stl").name == "ok.stl"                 # the mesh's own name: its file's


# --------------------------------------------------------------------------
# transform and placement


def test_transform_scale_rotate_mirror():
    box = box_mesh((1, 2, 3))
    assert transform(box, scale=2).volume() == pytest.approx(48)
    assert transform(box, scale=(1, 1, 2)).volume() == pytest.approx(12)
    mirrored = transform(box, scale=(-1, 1, 1))
    assert mirrored.volume() == pytest.approx(6)
    assert_closed_outward(mirrored)
    np.testing.assert_allclose(transform(box, rotate=(0, 0, 90)).size, [2, 1, 3], atol=1e-12)
    np.testing.assert_allclose(transform(box, rotate=(90, 0, 0)).size, [1, 3, 2], atol=1e-12)
    # x first, then z: the box's y (2) goes to z, then x (1) goes to y
    np.testing.assert_allclose(transform(box, rotate=(90, 0, 90)).size, [3, 1, 2], atol=1e-12)
    user_error("scale", transform, box, scale=0)
    user_error("scale", transform, box, scale=(1, 2))
    user_error("rotate", transform, box, rotate=(1, 2))


def test_place_on_bed_centres_and_drops():
    mesh = place_on_bed(box_mesh((10, 20, 5), (-50, 7, -3)), (200, 180, 150))
    lo, hi = mesh.bounds
    np.testing.assert_allclose(lo, [95, 80, 0])
    np.testing.assert_allclose(hi, [105, 100, 5])
    at = place_on_bed(box_mesh((10, 20, 5), (3, 3, 3)), (200, 180, 150), center=(20, 30))
    np.testing.assert_allclose(at.bounds[0], [15, 20, 0])


@pytest.mark.parametrize("scale, words", [
    (1e308, "scale 1e+308 makes the part larger than a number holds (at most 10000 mm a side)"),
    ((1e308, 1, 1), "scale 1e+308,1,1 makes the part larger than a number holds"),
    (1e300, "scale 1e+300 makes the part 2e+301 x 2e+301 x 2e+301 mm, larger than any printer"),
    (600, "scale 600 makes the part 12000.0 x 12000.0 x 12000.0 mm, larger than any printer"),
])
def test_a_scale_past_any_printer_is_refused(scale, words):
    """A part scaled past 10 m a side (MAX_PART_MM; no printer's bed) or past a float: one short
    line, no numpy overflow warning, no size of 300 digits (once "part height nan mm", or the bed's
    message with every digit of 2e301)."""
    import warnings

    from slicer.mesh import MAX_PART_MM

    assert MAX_PART_MM == 1e4
    box = Mesh(box_mesh((20, 20, 20)).vertices, box_mesh().faces, name="box20.stl")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        message = user_error("give a smaller factor", transform, box, scale=scale)
    assert message.startswith(f"box20.stl: {words}") and len(message) < 200, message
    assert transform(box, scale=500).size[0] == pytest.approx(10000)       # 10 m: the bed says no
    assert transform(Mesh(box.vertices * 1000, box.faces), scale=1).size[0] == 20000   # not scaled: the bed's


def test_place_on_bed_names_huge_sizes_in_a_few_figures():
    huge = Mesh(box_mesh((2e301, 2e301, 2e301)).vertices, box_mesh().faces, name="huge.stl")
    message = user_error("does not fit", place_on_bed, huge, (200, 180, 150))
    assert "(2e+301 x 2e+301 x 2e+301 mm)" in message and len(message) < 200, message


def test_place_on_bed_refuses_too_big_parts():
    big = Mesh(box_mesh((250, 20, 5)).vertices, box_mesh().faces, name="big.stl")
    message = user_error("does not fit", place_on_bed, big, (200, 180, 150))
    assert message.startswith("big.stl: ") and "250.0 x 20.0 x 5.0 mm" in message and "200 x 180 x 150 mm" in message
    user_error("does not fit", place_on_bed, box_mesh((10, 10, 200)), (200, 180, 150))
    user_error(r"centred at \(3, 50\)", place_on_bed, box_mesh((10, 10, 10)), (200, 180, 150), center=(3, 50))


# --------------------------------------------------------------------------
# building


def test_extrude_polygon_with_holes_and_parts():
    ring = shapely.Point(0, 0).buffer(10).difference(shapely.Point(0, 0).buffer(4))
    parts = shapely.MultiPolygon([ring, shapely.box(20, -2, 30, 2).difference(shapely.box(22, -1, 24, 1))])
    mesh = extrude_polygon(parts, 3.0, z0=1.0)
    assert mesh.volume() == pytest.approx(parts.area * 3.0, rel=1e-12)
    assert repair(mesh).repairs == ()
    assert_closed_outward(mesh)
    np.testing.assert_allclose(mesh.bounds[0][2], 1.0)
    np.testing.assert_allclose(mesh.bounds[1][2], 4.0)


def test_extrude_polygon_refuses_bad_input():
    user_error("valid", extrude_polygon, shapely.Polygon([(0, 0), (1, 1), (1, 0), (0, 1)]), 1.0)
    user_error("valid", extrude_polygon, shapely.Polygon(), 1.0)
    user_error("valid", extrude_polygon, shapely.LineString([(0, 0), (1, 1)]), 1.0)
    user_error("height", extrude_polygon, shapely.box(0, 0, 1, 1), 0.0)
    user_error("size", box_mesh, (1, 0, 1))


def test_demo_part():
    mesh = demo_mesh()
    assert mesh.name == "demo-part.stl"
    np.testing.assert_allclose(mesh.bounds[0], [0, 0, 0])
    np.testing.assert_allclose(mesh.bounds[1], [40, 30, 15])
    assert len(mesh.faces) <= 4000
    assert_closed_outward(mesh)
    exact = (40 * 30 - (4 - math.pi) * 25 - math.pi * 36) * 15
    assert mesh.volume() == pytest.approx(exact, rel=2e-3)


def test_quarter_turns_are_exact():
    box = box_mesh((1, 2, 3), (0.5, 0.25, 0.125))
    x, y, z = box.vertices.T
    np.testing.assert_array_equal(transform(box, rotate=(90, 0, 0)).vertices, np.column_stack([x, -z, y]))
    np.testing.assert_array_equal(transform(box, rotate=(0, -270, 0)).vertices, np.column_stack([z, y, -x]))
    np.testing.assert_array_equal(transform(box, rotate=(0, 0, 180)).vertices, np.column_stack([-x, -y, z]))
    flat = transform(box, rotate=(90, -270, 180))
    assert len(np.unique(flat.vertices[:, 2])) == 2


def test_unused_vertices_are_removed():
    box = box_mesh((2, 2, 2))
    stray = Mesh(np.vstack([[[-100, -100, -100]], box.vertices, [[1e6, 0, 0]]]), box.faces + 1)
    fixed = repair(stray)
    assert fixed.repairs == ("removed 2 unused vertices",)
    np.testing.assert_array_equal(fixed.vertices, box.vertices)


@settings(max_examples=60, deadline=None)
@given(picks=st.lists(st.integers(0, 30), min_size=3, max_size=300), seed=st.integers(0, 2**16))
def test_merged_vertices_are_the_first_of_each_place_in_the_order_first_seen(picks, seed):
    """_merge_vertices: one vertex per place (copies of 31 points, as an STL repeats a vertex in each of
    its faces), in the order the places first appear, each face's corners at the same places."""
    from slicer.mesh import _merge_vertices

    places = np.random.default_rng(seed).uniform(-50, 50, (31, 3)).round(3)
    picks = picks[: len(picks) // 3 * 3]
    v = places[picks]
    f = np.arange(len(v)).reshape(-1, 3)
    merged, faces, count = _merge_vertices(v, f)
    seen = list(dict.fromkeys(picks))
    assert np.array_equal(merged, places[seen]) and count == len(v) - len(seen)
    assert np.array_equal(merged[faces], v[f])


def test_coordinates_past_any_unit_are_refused_as_loaded(tmp_path):
    """An OBJ whose vertices lie 1e300 from the origin: refused as loaded, one line, not a numpy
    overflow warning and "the mesh is flat" (repair's pitch overflowed to infinity)."""
    import warnings

    from slicer.mesh import MAX_COORD

    assert MAX_COORD == 1e12
    box = box_mesh((1e300, 1e300, 1e300))
    path = tmp_path / "huge.obj"
    path.write_text("".join(f"v {float(x)!r} {float(y)!r} {float(z)!r}\n" for x, y, z in box.vertices)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in box.faces))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        message = user_error("7 vertices lie more than 1e[+]12 from the origin", load_mesh, path)
    assert message.startswith(f"{path}: ")
    assert load_mesh(_obj(tmp_path, box_mesh((1e9, 1e9, 1e9)))).size[0] == 1e9      # a km in microns: read


def _obj(folder, mesh):
    path = folder / "ok.obj"
    path.write_text("".join(f"v {float(x)!r} {float(y)!r} {float(z)!r}\n" for x, y, z in mesh.vertices)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in mesh.faces))
    return path


def test_a_big_binary_stl_loads_in_some_six_times_its_size(tmp_path):
    """A binary STL of 200,000 faces (10 MB): load_mesh's peak is about 6 times the file (its bytes
    dropped once parsed, float32 corners made float64 without a float32 copy, the parsed arrays
    taken into the Mesh instead of copied, the repair's temporaries a column or a block at a time;
    10.5 times before), and the mesh the same: the torus closed, 100,000 vertices, read-only."""
    import os
    import tracemalloc

    n, m = 400, 250
    i, j = (a.ravel() for a in np.meshgrid(np.arange(n), np.arange(m), indexing="ij"))
    u, w = 2 * np.pi * i / n, 2 * np.pi * j / m
    v = np.stack([(30 + 10 * np.cos(w)) * np.cos(u), (30 + 10 * np.cos(w)) * np.sin(u), 10 * np.sin(w)], axis=1)

    def at(a, b):
        return (a % n) * m + (b % m)

    f = np.concatenate([np.stack([at(i, j), at(i + 1, j), at(i + 1, j + 1)], axis=1),
                        np.stack([at(i, j), at(i + 1, j + 1), at(i, j + 1)], axis=1)])
    path = tmp_path / "torus.stl"
    write_stl(path, Mesh(v, f))
    tracemalloc.start()
    try:
        mesh = load_mesh(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    size = os.path.getsize(path)
    assert peak < 8 * size, peak / size
    assert len(mesh.faces) == 200_000 and len(mesh.vertices) == 100_000
    assert mesh.repairs == ("merged 500000 duplicate vertices",)
    assert mesh.volume() == pytest.approx(2 * np.pi ** 2 * 30 * 10 ** 2, rel=2e-3)
    assert not mesh.vertices.flags.writeable and not mesh.faces.flags.writeable
    assert_closed_outward(mesh)
