"""Mesh loading: BOP PLY, textured OBJ and GLB, units, obj_id mapping, errors."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from cli_helpers import assert_one_line_error, genflow_here
from genflow_cli.errors import InputError
from genflow_cli.io.meshes import MeshLibrary, load_mesh

EXAMPLE_MODELS = Path(__file__).resolve().parents[1] / "examples" / "lmo" / "models"


def textured_box(size: float = 100.0) -> trimesh.Trimesh:
    """A box whose texture is red on the left half of the image and blue on the right."""
    box = trimesh.creation.box(extents=(size, size, size))
    uv = (box.vertices[:, :2] / size + 0.5).clip(0, 1)
    image = np.zeros((8, 8, 3), np.uint8)
    image[:, :4] = (255, 0, 0)
    image[:, 4:] = (0, 0, 255)
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(image))
    return box


def test_bop_ply_matches_models_info():
    lib = MeshLibrary(EXAMPLE_MODELS)
    assert lib.obj_ids == [1, 5, 6, 8, 9, 10, 11, 12]
    info = json.loads((EXAMPLE_MODELS / "models_info.json").read_text())
    for obj_id in (1, 10):
        model = lib.get(obj_id)
        assert model.diameter == pytest.approx(info[str(obj_id)]["diameter"], abs=1e-3)
        assert model.vertices.dtype == np.float32 and model.faces.dtype == np.int32
        assert np.ptp(model.colors, axis=0).max() > 0.2, "vertex colours were lost"
        assert not model.is_textured
    assert len(lib.get(10).symmetries_discrete) == 1  # eggbox: a half turn about z
    assert len(lib.get(1).symmetries_discrete) == 0
    assert lib.get(1) is lib.get(1), "meshes load once"


def test_a_dense_convex_scan_gets_its_diameter_without_measuring_every_pair(tmp_path, monkeypatch):
    """A ball scanned at 40k vertices has them all on its hull: 800M pairs would need 6 GB (a
    scan of 160k, 100 GB: it did not load)."""
    import scipy.spatial.distance
    from scipy.spatial.distance import pdist

    from genflow_cli.io import meshes

    def few_pairs(points):
        assert len(points) <= meshes.DIAMETER_EXACT
        return pdist(points)

    ball = trimesh.creation.icosphere(subdivisions=6, radius=50.0)
    assert len(ball.vertices) > meshes.DIAMETER_EXACT
    ball.export(tmp_path / "ball.ply")
    with monkeypatch.context() as m:
        m.setattr(scipy.spatial.distance, "pdist", few_pairs)
        assert load_mesh(tmp_path / "ball.ply").diameter == pytest.approx(100.0, rel=2.5e-3)
    cloud = np.random.default_rng(0).normal(size=(3000, 3)) * (1.0, 2.0, 0.5)
    assert pdist(meshes._extremes(cloud)).max() == pytest.approx(pdist(cloud).max(), rel=2.5e-3)  # within the bound


def test_a_parsed_mesh_is_kept_for_the_next_load_until_its_file_changes(tmp_path, monkeypatch):
    from genflow_cli.io import meshes

    parses = []
    parse = meshes._parse
    monkeypatch.setattr(meshes, "_parse", lambda *args: parses.append(args[0].name) or parse(*args))
    ply = tmp_path / "obj_000005.ply"
    shutil.copy(EXAMPLE_MODELS / ply.name, ply)
    first, again = load_mesh(ply, 5), load_mesh(ply, 5)
    assert parses == [ply.name]  # the second from the cache
    for name in ("vertices", "faces", "normals", "colors", "points"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name))
    assert again.diameter == first.diameter and again.obj_id == 5 and again.path == ply
    assert load_mesh(ply, 5, units="cm").diameter == pytest.approx(10 * first.diameter)  # its own entry
    assert parses == [ply.name] * 2
    trimesh.creation.box(extents=(10, 20, 30)).export(ply)  # the file changes: parsed again
    assert load_mesh(ply, 5).diameter == pytest.approx(np.sqrt(1400), rel=1e-5)
    assert parses == [ply.name] * 3
    textured = tmp_path / "obj_000003.ply"  # a texture is another file (or none): parsed every time
    textured_box().export(textured)
    assert load_mesh(textured).is_textured and load_mesh(textured).is_textured
    assert parses[3:] == [textured.name] * 2
    (tmp_path / "a_file").write_text("")
    monkeypatch.setenv(meshes.MESHES_ENV, str(tmp_path / "a_file"))  # a cache folder that cannot be made
    assert load_mesh(ply, 5).diameter == pytest.approx(np.sqrt(1400), rel=1e-5)


def test_surface_points_fixed_and_on_surface(tmp_path):
    trimesh.creation.box(extents=(40, 60, 80)).export(tmp_path / "obj_000001.ply")
    a = load_mesh(tmp_path / "obj_000001.ply", 1)
    b = load_mesh(tmp_path / "obj_000001.ply", 1)
    np.testing.assert_array_equal(a.points, b.points)
    # on a box's surface, some coordinate sits at its half extent
    gap = np.abs(np.abs(a.points) - [20, 30, 40]).min(axis=1)
    assert gap.max() < 1e-3
    assert np.ptp(a.points, axis=0) == pytest.approx([40, 60, 80], rel=0.02)


@pytest.mark.parametrize("suffix", [".obj", ".glb"])
def test_textured_mesh_keeps_texture(tmp_path, suffix):
    path = tmp_path / f"obj_000003{suffix}"
    textured_box().export(path)
    model = MeshLibrary(tmp_path).get(3)
    assert model.is_textured
    assert model.uv.shape == (len(model.vertices), 2)
    colours = {tuple(c) for c in model.texture.reshape(-1, 3)}
    assert colours == {(255, 0, 0), (0, 0, 255)}
    assert model.diameter == pytest.approx(100 * np.sqrt(3), rel=1e-4)


@pytest.mark.parametrize("damage", ["missing", "not an image", "cut short"])
def test_an_obj_whose_texture_cannot_be_read_is_drawn_untextured_and_says_so_once(tmp_path, caplog, damage):
    """trimesh drops a map_Kd texture it cannot read without a word: the mesh would draw in its base
    colour unexplained."""
    path = tmp_path / "obj_000003.obj"
    textured_box().export(path)
    (texture,) = tmp_path.glob("*.png")
    whole = texture.read_bytes()
    if damage == "missing":
        texture.unlink()
    else:
        texture.write_bytes(b"\x89PNG\r\n\x1a\nxxxx" if damage == "not an image" else whole[: len(whole) - 20])
    library = MeshLibrary(tmp_path)
    with caplog.at_level(logging.WARNING, logger="genflow"):
        assert not library.get(3).is_textured and not library.get(3).is_textured
    (warning,) = [r.getMessage() for r in caplog.records]
    assert str(path) in warning and texture.name in warning and "drawn untextured" in warning


def test_units_scale_to_mm_and_warn_when_implausible(tmp_path, caplog):
    trimesh.creation.box(extents=(0.1, 0.2, 0.3)).export(tmp_path / "obj_000001.ply")
    in_m = load_mesh(tmp_path / "obj_000001.ply", 1, units="m")
    assert in_m.diameter == pytest.approx(np.sqrt(0.14) * 1000, rel=1e-5)
    assert in_m.vertices[:, 2].max() == pytest.approx(150.0, rel=1e-5)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="genflow"):
        load_mesh(tmp_path / "obj_000001.ply", 1, units="mm")  # a 0.37 mm object
    assert "implausible" in caplog.text and "--mesh-units" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="genflow"):
        load_mesh(tmp_path / "obj_000001.ply", 1, units="m")  # 37 cm: fine
        trimesh.creation.box(extents=(3000, 3000, 3000)).export(tmp_path / "obj_000002.ply")
    assert caplog.text == ""
    with caplog.at_level(logging.WARNING, logger="genflow"):
        load_mesh(tmp_path / "obj_000002.ply", 2, units="m")  # a 5.2 km object
    assert "implausible" in caplog.text


def test_mapping_file_names_objects(tmp_path):
    trimesh.creation.box(extents=(50, 50, 50)).export(tmp_path / "mug.ply")
    textured_box().export(tmp_path / "drill.glb")
    (tmp_path / "objects.json").write_text(json.dumps({"7": "mug.ply", "12": "drill.glb"}))
    lib = MeshLibrary(tmp_path)
    assert lib.obj_ids == [7, 12]
    assert lib.names == {7: "mug", 12: "drill"}  # what pictures label them with
    assert MeshLibrary(EXAMPLE_MODELS).names == {}  # BOP names: the obj_id alone
    assert lib.get(7).diameter == pytest.approx(50 * np.sqrt(3), rel=1e-5)
    assert lib.get(12).is_textured


def test_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="mesh folder not found"):
        MeshLibrary(tmp_path / "nope")
    with pytest.raises(InputError, match="mesh file not found"):  # a name with a mesh's suffix: a file was meant
        MeshLibrary(tmp_path / "obj_000002.ply")
    with pytest.raises(InputError, match="no meshes found"):
        MeshLibrary(tmp_path)
    shutil.copy(EXAMPLE_MODELS / "obj_000001.ply", tmp_path / "obj_000001.ply")
    (tmp_path / "obj_000002.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nend_header\n\x00")
    lib = MeshLibrary(tmp_path)
    with pytest.raises(InputError, match="obj_id 4 has no mesh"):
        lib.get(4)
    with pytest.raises(InputError) as err:
        lib.get(2)
    assert "obj_000002.ply" in str(err.value)
    assert lib.get(1).obj_id == 1, "one bad mesh does not spoil the others"
    (tmp_path / "objects.json").write_text('{"5": "mug.ply",}')
    with pytest.raises(InputError, match=r"objects.json: malformed JSON at line 1"):
        MeshLibrary(tmp_path)
    with pytest.raises(InputError, match="unknown mesh unit"):
        MeshLibrary(EXAMPLE_MODELS, units="inch")


def write_ascii_ply(path: Path, vertices, faces) -> Path:
    lines = ["ply", "format ascii 1.0", f"element vertex {len(vertices)}", "property float x", "property float y",
             "property float z", f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(map(str, v)) for v in vertices] + [" ".join(map(str, [len(f), *f])) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("bad", [5941, 4, -1])
def test_a_face_past_the_vertices_is_refused_in_every_format(tmp_path, bad):
    """trimesh's PLY reader takes a face index past the vertices (sampling the surface then failed
    with an IndexError) or a negative one (numpy counts it from the end); its OBJ and OFF readers refuse them."""
    square = [(0, 0, 0), (50, 0, 0), (50, 50, 0), (0, 50, 0)]
    ply = write_ascii_ply(tmp_path / "obj_000001.ply", square, [(0, 1, 2), (0, 2, bad)])
    with pytest.raises(InputError, match=rf"face 1 indexes vertex {bad}, but the mesh has 4 vertices \(0 to 3\)") as err:
        load_mesh(ply)
    assert err.value.path == ply
    binary = tmp_path / "obj_000002.ply"
    trimesh.Trimesh(vertices=square, faces=[(0, 1, 2), (0, 2, 3)], process=False).export(binary)
    data = bytearray(binary.read_bytes())
    data[-4:] = np.int32(bad).tobytes()  # the last face's last index
    binary.write_bytes(bytes(data))
    with pytest.raises(InputError, match=f"face 1 indexes vertex {bad}"):
        load_mesh(binary)
    obj = tmp_path / "obj_000003.obj"
    obj.write_text("v 0 0 0\nv 50 0 0\nv 50 50 0\nf 1 2 9\n")
    with pytest.raises(InputError, match="obj_000003.obj"):
        load_mesh(obj)
    off = tmp_path / "obj_000004.off"
    off.write_text("OFF\n3 1 0\n0 0 0\n50 0 0\n50 50 0\n3 0 1 9\n")
    with pytest.raises(InputError, match="obj_000004.off"):
        load_mesh(off)


def test_a_mesh_without_extent_is_refused(tmp_path):
    """All vertices at one point: diameter 0 mm, an object with nothing to render (estimate wrote t = 0, 0, 0)."""
    point = write_ascii_ply(tmp_path / "obj_000001.ply", [(10, 20, 30)] * 3, [(0, 1, 2)])
    with pytest.raises(InputError, match="mesh diameter is 0 mm") as err:
        load_mesh(point)
    assert err.value.path == point
    with pytest.raises(InputError, match="mesh diameter is 0 mm"):
        load_mesh(point)  # from the mesh cache too


def test_a_single_mesh_file_is_the_one_object_its_bop_name_numbers(tmp_path):
    """`--meshes models/obj_000010.ply`: a library of obj_id 10 alone, with the symmetries that the
    models_info.json beside it gives (as its folder would)."""
    lib = MeshLibrary(EXAMPLE_MODELS / "obj_000010.ply")
    assert lib.obj_ids == [10] and 10 in lib and 1 not in lib
    folder = MeshLibrary(EXAMPLE_MODELS).get(10)
    np.testing.assert_array_equal(lib.get(10).vertices, folder.vertices)
    np.testing.assert_array_equal(lib.get(10).symmetries_discrete, folder.symmetries_discrete)
    assert len(folder.symmetries_discrete) == 1  # eggbox: a half turn about z
    with pytest.raises(InputError, match=r"obj_000010.ply: obj_id 1 has no mesh \(have \[10\]\)"):
        lib.get(1)
    ape = tmp_path / "ape.ply"
    shutil.copy(EXAMPLE_MODELS / "obj_000001.ply", ape)
    with pytest.raises(InputError, match=r"must be named obj_NNNNNN\{\.ply,.*obj_000005.ply is 5\): rename it, or give its folder") as err:
        MeshLibrary(ape)
    assert err.value.path == ape
    assert lib.side_files == [EXAMPLE_MODELS / "models_info.json", EXAMPLE_MODELS / "objects.json"]  # no output may be these


def test_the_cli_takes_a_single_mesh_file_and_refuses_one_without_an_obj_id_in_one_line(tmp_path):
    args = ["--camera", EXAMPLE_MODELS.parent / "camera.json", "--obj-id", 5, "--pose", "1 0 0 0 1 0 0 0 1 0 0 500"]
    result = genflow_here("render", "--meshes", EXAMPLE_MODELS / "obj_000005.ply", *args, "--out", tmp_path / "alone.png")
    assert result.returncode == 0, result.stderr
    assert np.asarray(Image.open(tmp_path / "alone.png")).any()
    shutil.copy(EXAMPLE_MODELS / "obj_000005.ply", tmp_path / "can.ply")
    result = genflow_here("render", "--meshes", tmp_path / "can.ply", *args, "--out", tmp_path / "can.png")
    assert_one_line_error(result, "can.ply", "obj_NNNNNN", "give its folder")


@pytest.mark.parametrize("units", ["mm", "cm"])
def test_a_mesh_in_memory_is_prepared_as_its_file_is(units):
    """The Python API's meshes in memory: the same units, diameter, colours, normals and surface
    sample as the file they were read from, so they give the same poses."""
    from_file = MeshLibrary(EXAMPLE_MODELS, units).get(1)
    in_memory = MeshLibrary({1: trimesh.load(EXAMPLE_MODELS / "obj_000001.ply", process=False)}, units).get(1)
    for name in ("vertices", "faces", "normals", "colors", "points"):
        np.testing.assert_array_equal(getattr(in_memory, name), getattr(from_file, name))
    assert in_memory.diameter == from_file.diameter and in_memory.obj_id == 1 and in_memory.path is None


def test_meshes_in_memory_keep_textures_and_are_checked_as_files_are():
    box = textured_box()
    lib = MeshLibrary({3: box, 4: trimesh.Scene(box), 1: EXAMPLE_MODELS / "obj_000001.ply"})
    assert lib.obj_ids == [1, 3, 4] and lib.paths == {1: EXAMPLE_MODELS / "obj_000001.ply"}
    for obj_id in (3, 4):  # a trimesh.Scene is what trimesh.load gives for a GLB
        model = lib.get(obj_id)
        assert model.is_textured and {tuple(c) for c in model.texture.reshape(-1, 3)} == {(255, 0, 0), (0, 0, 255)}
        assert model.diameter == pytest.approx(100 * np.sqrt(3), rel=1e-4)
    assert lib.get(1).diameter == MeshLibrary(EXAMPLE_MODELS).get(1).diameter
    flat = trimesh.Trimesh(vertices=[(0, 0, 0), (np.nan, 0, 0), (0, 1, 0)], faces=[(0, 1, 2)], process=False)
    with pytest.raises(InputError, match=r"^meshes\[2\]: mesh has non-finite vertex coordinates$"):
        MeshLibrary({2: flat}).get(2)
    with pytest.raises(TypeError, match=r"meshes\[2\] must be a trimesh.Trimesh or a mesh file's path, not ndarray"):
        MeshLibrary({2: np.zeros((3, 3))})
    with pytest.raises(TypeError, match="keys must be obj_ids"):
        MeshLibrary({"2": box})
    with pytest.raises(InputError, match="meshes is empty"):
        MeshLibrary({})


def test_two_meshes_for_one_obj_id_are_named_and_the_first_is_used(tmp_path, caplog):
    shutil.copy(EXAMPLE_MODELS / "obj_000001.ply", tmp_path / "obj_000001.ply")
    trimesh.creation.box((10.0, 10.0, 10.0)).export(tmp_path / "obj_000001.stl")
    with caplog.at_level(logging.WARNING, logger="genflow"):
        library = MeshLibrary(tmp_path)
    assert library.paths[1].name == "obj_000001.ply"
    assert any("obj_id 1 has two meshes, obj_000001.ply and obj_000001.stl" in r.getMessage() for r in caplog.records)
    caplog.clear()
    (tmp_path / "objects.json").write_text('{"1": "obj_000001.stl"}')  # it says which: nothing to warn of
    with caplog.at_level(logging.WARNING, logger="genflow"):
        library = MeshLibrary(tmp_path)
    assert library.paths[1].name == "obj_000001.stl" and not any("two meshes" in r.getMessage() for r in caplog.records)


def test_the_files_a_mesh_names_are_inputs_and_the_rest_of_its_folder_is_not(tmp_path):
    """An OBJ's material libraries and their textures (options before the name), a PLY's
    TextureFile; a run's own outputs beside the mesh are not inputs (a rerun would be refused)."""
    (tmp_path / "tex").mkdir()
    (tmp_path / "obj_000001.obj").write_text("mtllib m.mtl\nusemtl skin\nv 0 0 0\n")
    (tmp_path / "m.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd -s 1 1 1 tex/skin.png\nbump bumps.png\n")
    (tmp_path / "obj_000002.ply").write_text("ply\nformat ascii 1.0\ncomment TextureFile wood.jpg\nelement vertex 0\nend_header\n")
    (tmp_path / "poses.csv").write_text("mine")
    assert {p.relative_to(tmp_path).as_posix() for p in MeshLibrary(tmp_path).side_files} == {
        "m.mtl", "tex/skin.png", "bumps.png", "wood.jpg", "models_info.json", "objects.json"}


def test_a_ply_of_quads_cut_short_is_refused(tmp_path):
    """Triangulated, the 2 quads that are there make 4 triangles, more than the 3 faces declared."""
    path = tmp_path / "obj_000001.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
                    "element face 3\nproperty list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n10 0 0\n10 10 0\n0 10 0\n4 0 1 2 3\n4 0 1 2 3\n")
    with pytest.raises(InputError, match="cut short: its header declares 3 face entries, it holds 2"):
        load_mesh(path)
