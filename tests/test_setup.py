"""Setups: the nature2019 preset, validation messages, OBJ meshes and multi-part occluders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import SMALL_TOML, assert_one_line_error, free_transport, relative_error, run_cli
from periscope.engine.errors import InputError, SetupError
from periscope.engine.model.geometry import load_obj
from periscope.engine.model.oracle import oracle_coverage_transport
from periscope.engine.model.setup import list_presets, load_setup, load_setup_text
from periscope.engine.model.transport import TransportModel

# ------------------------------------------------------------------ preset


def test_nature2019_preset_has_the_published_numbers() -> None:
    assert "nature2019" in list_presets()
    s = load_setup("nature2019")
    assert s.wall.distance == pytest.approx(1.03)
    assert s.wall.shape == (126, 126) and s.wall.size == 15_876
    assert s.wall.x_range == pytest.approx((0.5128, 0.9500))
    assert s.wall.z_range == pytest.approx((0.0482, 0.4854))
    fov = (s.wall.x_range[1] - s.wall.x_range[0], s.wall.z_range[1] - s.wall.z_range[0])
    assert fov == pytest.approx((0.437, 0.437), abs=1e-3)  # 43.7 cm square
    assert s.scene.shape == (29, 36) and s.scene.size == 1_044
    assert s.scene.subsamples**2 == 64  # L = 64
    # the scene region ends at the screen's edges (offset 0.021 + 0.408, 0.136 + 0.3085);
    # patches are about 1.1 cm (the paper: 1.12 × 1.05 cm; the published code's pitch
    # is 1.147 × 1.092 cm because of its linspace discretization)
    assert s.scene.x_range[1] == pytest.approx(0.021 + 0.408, abs=1e-4)
    assert s.scene.z_range[1] == pytest.approx(0.136 + 0.3085, abs=1e-4)
    assert s.scene.patch_width == pytest.approx(0.0112, rel=0.05)
    assert s.scene.patch_height == pytest.approx(0.0105, rel=0.05)
    assert s.emitter.falloff_vertical == 20 and s.emitter.falloff_horizontal == 1
    assert s.emitter.matlab_vertical_axis is False
    (part,) = s.occluder.parts
    assert part.kind == "plate"
    assert part.size == pytest.approx((0.077, 0.075))
    assert part.stand_width == pytest.approx(0.007)
    assert s.occluder.position == pytest.approx((0.470, 0.570, 0.204))
    assert s.search.x == pytest.approx((0.1, 0.6))
    assert s.search.y == pytest.approx((0.1, 0.6))
    assert s.search.z == pytest.approx((0.0, 0.3))


def test_preset_occluder_geometry() -> None:
    """Plate lower-left corner at the anchor; the stand runs from the floor to the plate."""
    s = load_setup("nature2019")
    tris = s.occluder.triangles(s.occluder.position)
    assert tris.shape == (4, 3, 3)
    plate, stand = tris[:2].reshape(-1, 3), tris[2:].reshape(-1, 3)
    np.testing.assert_allclose(plate.min(0), (0.470, 0.570, 0.204))
    np.testing.assert_allclose(plate.max(0), (0.547, 0.570, 0.279))
    np.testing.assert_allclose(stand.min(0), (0.5085 - 0.0035, 0.570, 0.0))
    np.testing.assert_allclose(stand.max(0), (0.5085 + 0.0035, 0.570, 0.204))


def test_example_chair_setup_loads() -> None:
    """examples/chair: the nature2019 grids with the 32-triangle chair mesh (8 × 8 × 24 cm)."""
    path = Path(__file__).resolve().parents[1] / "examples" / "chair" / "chair.toml"
    setup = load_setup(str(path))
    reference = load_setup("nature2019")
    assert setup.occluder.triangle_count == 32 and not setup.occluder.is_flat_plate
    assert setup.wall == reference.wall and setup.scene == reference.scene
    tris = setup.occluder.triangles(np.zeros(3))
    extent = tris.reshape(-1, 3).max(axis=0) - tris.reshape(-1, 3).min(axis=0)
    np.testing.assert_allclose(extent, [0.08, 0.08, 0.24], atol=1e-9)
    assert setup.occluder.position == pytest.approx((0.47, 0.53, 0.08))


def test_small_toml_loads() -> None:
    s = load_setup_text(SMALL_TOML)
    assert s.wall.shape == (16, 20) and s.scene.shape == (6, 7) and s.scene.subsamples == 3
    assert s.name == "small"


def test_optional_tables_take_defaults() -> None:
    """[emitter] and [search] may be left out; the defaults are documented values."""
    text = SMALL_TOML.split("[emitter]")[0] + "[occluder]" + SMALL_TOML.split("[occluder]")[1]
    text = text.split("[search]")[0]
    s = load_setup_text(text)
    assert (s.emitter.falloff_vertical, s.emitter.falloff_horizontal) == (20.0, 1.0)
    assert 0 < s.search.y[0] < s.search.y[1] < s.wall.distance


# ---------------------------------------------------------- bad setups


def replace_once(text: str, old: str, new: str) -> str:
    assert text.count(old) == 1, old
    return text.replace(old, new)


PLATE = 'shape = "plate"\nsize = [0.077, 0.075]'
POSITION = "position = [0.470, 0.570, 0.204]"
MESH = 'mesh = "m.obj"'
TRIANGLE = "v 0 0 0\nv 0.1 0 0\nv 0 0 0.1\n"


def case(case_id: str, old: str, new: str, words: list[str], obj: str | None = None):
    """A bad setup: SMALL_TOML with ``old`` replaced by ``new`` (and m.obj holding ``obj``)."""
    return pytest.param((old, new), obj, words, id=case_id)


BAD_SETUPS = [
    case("missing-key", "distance = 1.03\n", "", ["wall", "distance", "missing"]),
    case("missing-occluder-shape", 'shape = "plate"\n', "", ["occluder", "shape", "missing"]),
    case("unknown-key", "subsamples = 3\n", "subsamples = 3\ncolour = 1\n", ["colour", "unknown"]),
    case("unknown-table", 'name = "small"\n', 'name = "small"\n[camera]\nf = 1\n', ["camera"]),
    case("size-zero", "[0.077, 0.075]", "[0.0, 0.075]", ["size", "positive"]),
    case("size-negative", "[0.077, 0.075]", "[0.077, -0.075]", ["size", "positive"]),
    case("distance-zero", "distance = 1.03", "distance = 0", ["distance", "positive"]),
    case("stand-negative", "stand_width = 0.007", "stand_width = -0.01", ["stand_width"]),
    case("position-behind-wall", POSITION, "position = [0.47, 1.2, 0.2]", ["position", "outside"]),
    case("position-on-scene", POSITION, "position = [0.47, 0.0, 0.2]", ["position", "outside"]),
    case(
        "box-through-wall",
        PLATE,
        'shape = "box"\nsize = [0.05, 0.5, 0.05]',
        ["position", "outside"],
    ),
    case("position-two-numbers", POSITION, "position = [0.47, 0.57]", ["position"]),
    case("range-reversed", "[0.0162, 0.429]", "[0.429, 0.0162]", ["scene", "x_range", "reversed"]),
    case("range-empty", "[0.0482, 0.4854]", "[0.2, 0.2]", ["wall", "z_range"]),
    case("shape-zero", "shape = [16, 20]", "shape = [0, 20]", ["wall", "shape"]),
    case("shape-zero-cols", "shape = [6, 7]", "shape = [6, 0]", ["scene", "shape"]),
    case("shape-not-int", "shape = [6, 7]", "shape = [6.5, 7]", ["scene", "shape"]),
    case("subsamples-zero", "subsamples = 3", "subsamples = 0", ["subsamples"]),
    case("bad-occluder-shape", 'shape = "plate"', 'shape = "sphere"', ["shape", "sphere"]),
    case("mesh-missing-file", PLATE, 'mesh = "nope.obj"', ["mesh", "not found"]),
    case("mesh-and-shape", PLATE, PLATE + "\n" + MESH, ["mesh"], TRIANGLE + "f 1 2 3\n"),
    case(
        "obj-malformed-vertex",
        PLATE,
        MESH,
        ["m.obj", "line 2", "malformed"],
        "v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n",
    ),
    case(
        "obj-malformed-face", PLATE, MESH, ["m.obj", "line 4", "malformed"], TRIANGLE + "f 1 2 x\n"
    ),
    case("obj-index-out-of-range", PLATE, MESH, ["m.obj", "range"], TRIANGLE + "f 1 2 7\n"),
    case("obj-two-vertex-face", PLATE, MESH, ["m.obj", "3 vertices"], TRIANGLE + "f 1 2\n"),
    case("obj-empty", PLATE, MESH, ["m.obj", "no faces"], ""),
    case("obj-no-faces", PLATE, MESH, ["m.obj", "no faces"], "# vertices only\n" + TRIANGLE),
    case("invalid-toml", "[wall]\n", "[wall\n", ["invalid TOML"]),
    case("wrong-type", "distance = 1.03", 'distance = "far"', ["distance", "number"]),
]
CASES = {p.id: p.values for p in BAD_SETUPS}


def write_bad_setup(tmp_path: Path, edit, mesh_text: str | None) -> Path:
    text = replace_once(SMALL_TOML, *edit)
    if mesh_text is not None:
        (tmp_path / "m.obj").write_text(mesh_text)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(("edit", "mesh_text", "words"), BAD_SETUPS)
def test_bad_setup_gives_one_line_naming_the_key(tmp_path, edit, mesh_text, words) -> None:
    path = write_bad_setup(tmp_path, edit, mesh_text)
    with pytest.raises(SetupError) as info:
        load_setup(path)
    message = str(info.value)
    assert "\n" not in message, message
    for word in words:
        assert word.lower() in message.lower(), f"{word!r} not in {message!r}"
    assert isinstance(info.value, InputError)


# one case per kind of mistake on the command line (the messages are checked above)
CLI_CASES = [
    "missing-key",
    "unknown-key",
    "size-zero",
    "position-behind-wall",
    "range-reversed",
    "shape-zero",
    "mesh-missing-file",
    "obj-malformed-vertex",
    "obj-empty",
    "invalid-toml",
]


@pytest.mark.parametrize("case", CLI_CASES)
def test_bad_setup_on_the_command_line_exits_2(tmp_path, case) -> None:
    edit, mesh_text, words = CASES[case]
    path = write_bad_setup(tmp_path, edit, mesh_text)
    out = tmp_path / "A.npy"
    proc = run_cli("transport", "--setup", str(path), "--out", str(out))
    assert_one_line_error(proc, *words)
    assert not out.exists()


def test_unknown_setup_name_exits_2(tmp_path) -> None:
    proc = run_cli("transport", "--setup", "nature2020", "--out", str(tmp_path / "A.npy"))
    assert_one_line_error(proc, "nature2020", "nature2019")


# ------------------------------------------------------------- OBJ loading


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_obj_quads_and_polygons_are_fan_triangulated(tmp_path) -> None:
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1], [0.5, 0, 1.5]], dtype=float)
    text = "".join(f"v {x} {y} {z}\n" for x, y, z in verts) + "f 1 2 3 4\nf 1 2 3 4 5\n"
    tris = load_obj(write(tmp_path, "quad.obj", text))
    assert tris.shape == (5, 3, 3)
    expected = verts[[[0, 1, 2], [0, 2, 3], [0, 1, 2], [0, 2, 3], [0, 3, 4]]]
    np.testing.assert_array_equal(tris, expected)


def test_obj_negative_indices_count_from_the_last_vertex_so_far(tmp_path) -> None:
    text = (
        "v 0 0 0\nv 1 0 0\nv 0 0 1\n"
        "f -3 -2 -1\n"  # vertices 1, 2, 3
        "v 2 0 0\nv 2 0 2\n"
        "f -1 -2 -4\n"  # vertices 5, 4, 2
    )
    tris = load_obj(write(tmp_path, "neg.obj", text))
    np.testing.assert_array_equal(tris[0], [[0, 0, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_array_equal(tris[1], [[2, 0, 2], [2, 0, 0], [1, 0, 0]])


def test_obj_slash_forms_and_ignored_records(tmp_path) -> None:
    text = (
        "# a comment\no thing\ng group\nmtllib x.mtl\nusemtl black\ns off\n"
        "v 0 0 0\nv 1 0 0\nv 1 0 1\nv 0 0 1  # trailing comment\n"
        "vt 0 0\nvt 1 0\nvt 1 1\nvn 0 -1 0\n"
        "f 1/1/1 2/2/1 3/3/1\n"
        "f 1//1 3//1 4//1\n"
        "f 1/1 2/2 4/3\n"
    )
    tris = load_obj(write(tmp_path, "slash.obj", text))
    assert tris.shape == (3, 3, 3)
    np.testing.assert_array_equal(tris[0], [[0, 0, 0], [1, 0, 0], [1, 0, 1]])
    np.testing.assert_array_equal(tris[1], [[0, 0, 0], [1, 0, 1], [0, 0, 1]])
    np.testing.assert_array_equal(tris[2], [[0, 0, 0], [1, 0, 0], [0, 0, 1]])


def test_obj_index_zero_is_rejected(tmp_path) -> None:
    with pytest.raises(SetupError, match="out of range"):
        load_obj(write(tmp_path, "zero.obj", "v 0 0 0\nv 1 0 0\nv 0 0 1\nf 0 1 2\n"))


def box_obj(lo, hi, first: int) -> str:
    """An axis-aligned box as 8 vertices and 6 quads (1-based indices from ``first``)."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = [(x, y, z) for z in (z0, z1) for y in (y0, y1) for x in (x0, x1)]
    quads = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    lines = [f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in v]
    lines += ["f " + " ".join(str(first + i) for i in q) for q in quads]
    return "\n".join(lines) + "\n"


#: seat, back, four legs, a cross bar (metres, relative to the anchor)
CHAIR_BOXES = [
    ((0.0, 0.0, 0.045), (0.06, 0.05, 0.051)),
    ((0.0, 0.045, 0.051), (0.06, 0.05, 0.11)),
    ((0.0, 0.0, 0.0), (0.005, 0.005, 0.045)),
    ((0.055, 0.0, 0.0), (0.06, 0.005, 0.045)),
    ((0.0, 0.045, 0.0), (0.005, 0.05, 0.045)),
    ((0.055, 0.045, 0.0), (0.06, 0.05, 0.045)),
    ((0.005, 0.02, 0.02), (0.055, 0.024, 0.024)),
]


def chair_obj() -> str:
    return "o chair\n" + "".join(
        box_obj(lo, hi, 1 + 8 * i) for i, (lo, hi) in enumerate(CHAIR_BOXES)
    )


def chair_setup_text(mesh: str = "chair.obj") -> str:
    """SMALL_TOML on smaller grids with the chair mesh as the occluder."""
    text = SMALL_TOML.replace("shape = [16, 20]", "shape = [16, 16]")
    text = replace_once(text, "shape = [6, 7]\nsubsamples = 3", "shape = [4, 5]\nsubsamples = 2")
    text = replace_once(text, "stand_width = 0.007\n", "")
    text = replace_once(text, PLATE, f'mesh = "{mesh}"')
    return replace_once(text, POSITION, "position = [0.46, 0.52, 0.16]")


def test_chair_obj_loads_relative_to_the_setup_file(tmp_path, monkeypatch) -> None:
    folder = tmp_path / "experiment"
    folder.mkdir()
    (folder / "chair.obj").write_text(chair_obj())
    (folder / "chair.toml").write_text(chair_setup_text())
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # the mesh path is relative to the setup, not the cwd
    s = load_setup(folder / "chair.toml")
    (part,) = s.occluder.parts
    assert part.kind == "mesh"
    tris = s.occluder.triangles(s.occluder.position)
    assert tris.shape == (7 * 12, 3, 3)
    pts = tris.reshape(-1, 3)
    np.testing.assert_allclose(pts.min(0), np.array([0.46, 0.52, 0.16]), atol=1e-9)
    np.testing.assert_allclose(
        pts.max(0), np.array([0.46, 0.52, 0.16]) + [0.06, 0.05, 0.11], atol=1e-9
    )
    # the chair shadows, and kernel and oracle agree on it
    a = TransportModel(s).matrix(s.occluder.position)  # the mesh's exact coverage
    b = oracle_coverage_transport(s, s.occluder.position)
    assert relative_error(a, b) <= 1e-5
    assert np.mean(b < free_transport(s) * 0.999) > 0.02


def test_chair_setup_on_the_command_line(tmp_path) -> None:
    (tmp_path / "chair.obj").write_text(chair_obj())
    (tmp_path / "chair.toml").write_text(chair_setup_text())
    out = tmp_path / "A.npy"
    proc = run_cli("transport", "--setup", "chair.toml", "--out", str(out), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    a = np.load(out)
    s = load_setup(tmp_path / "chair.toml")
    np.testing.assert_allclose(a, TransportModel(s).matrix(s.occluder.position), rtol=1e-6, atol=0)


def test_in_memory_setup_cannot_refer_to_a_mesh() -> None:
    with pytest.raises(SetupError, match="mesh"):
        load_setup_text(chair_setup_text())


def test_multi_part_occluder(tmp_path) -> None:
    (tmp_path / "bar.obj").write_text(box_obj((0, 0, 0), (0.1, 0.01, 0.01), 1))
    text = replace_once(
        SMALL_TOML,
        'shape = "plate"\nsize = [0.077, 0.075]\nstand_width = 0.007\n',
        "",
    )
    text += """
[[occluder.part]]
shape = "plate"
size = [0.077, 0.075]
stand_width = 0.007

[[occluder.part]]
shape = "box"
size = [0.02, 0.03, 0.04]
offset = [0.1, 0.01, 0.02]

[[occluder.part]]
mesh = "bar.obj"
offset = [-0.05, 0.0, 0.09]
"""
    path = tmp_path / "multi.toml"
    path.write_text(text)
    s = load_setup(path)
    assert [p.kind for p in s.occluder.parts] == ["plate", "box", "mesh"]
    assert s.occluder.position == pytest.approx((0.470, 0.570, 0.204))
    anchor = np.array(s.occluder.position)
    plate, box, bar = (p.triangles(anchor).reshape(-1, 3) for p in s.occluder.parts)
    assert plate.shape[0] == 4 * 3  # plate + stand
    np.testing.assert_allclose(plate.min(0), [0.470, 0.570, 0.0])  # the stand reaches the floor
    np.testing.assert_allclose(box.min(0), anchor + [0.1, 0.01, 0.02])
    np.testing.assert_allclose(box.max(0), anchor + [0.12, 0.04, 0.06])
    np.testing.assert_allclose(bar.min(0), anchor + [-0.05, 0.0, 0.09])
    assert s.occluder.triangles(anchor).shape == (4 + 12 + 12, 3, 3)
    # each part shadows: the whole occluder darkens more than the plate alone
    a = TransportModel(s).matrix(anchor)  # several parts: the mesh's exact coverage
    b = oracle_coverage_transport(s, anchor)
    assert relative_error(a, b) <= 1e-5
    plate_only = load_setup_text(SMALL_TOML)
    assert np.sum(b) < 0.999 * np.sum(oracle_coverage_transport(plate_only, anchor))
