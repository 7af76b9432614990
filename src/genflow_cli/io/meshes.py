"""Object meshes: PLY (BOP models, vertex colours), OBJ+MTL+texture, GLB/GLTF, through trimesh.

Inside genflow every length is in millimetres, as in BOP. A mesh folder maps obj_ids to files either
by BOP names (`obj_000005.ply`) or by a mapping file `objects.json` in the folder
(`{"5": "drill.obj", "7": "sub/mug.glb"}`), which wins where both exist; a single mesh file is one
object, by its BOP name; the Python API may also give meshes in memory, which are prepared as a
file's are. Meshes load lazily, once: a run over one object never pays for (or fails on) the others.
"""

from __future__ import annotations

import hashlib
import io
import logging
import numbers
import os
import re
import weakref
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Generic, TypeVar

import numpy as np
import trimesh
from PIL import Image

from ..cache import cache_folder, read_arrays, write_arrays
from ..errors import InputError
from .bop import read_symmetries
from .jsonfile import read_json

log = logging.getLogger("genflow")

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".stl", ".off")
UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
DEFAULT_UNITS = "mm"  # BOP's
MAPPING_FILE = "objects.json"
BOP_NAME = re.compile(r"^obj_(\d+)$")
BOP_FILES = f"obj_NNNNNN{{{','.join(MESH_SUFFIXES)}}}"  # how messages spell a BOP-named mesh file
MESH_OBJECTS = (trimesh.Trimesh, trimesh.Scene)  # what a mesh given in memory may be (trimesh.load gives either)
N_SURFACE_POINTS = 2048
PLAUSIBLE_DIAMETER_MM = (5.0, 5000.0)
DIAMETER_EXACT = 5000  # hull vertices whose pairs are all measured (12.5M distances, 100 MB)
DIAMETER_DIRECTIONS = 500  # else: the extremes along this many directions (0.25% short at worst)
DEFAULT_GREY = (0.7, 0.7, 0.7)
MESHES_ENV = "GENFLOW_MESHES"  # the mesh cache's folder, if not ~/.cache/genflow/meshes
CACHE_FORMAT = 1  # of the cached meshes: a change to what `_parse` makes must raise it
ONE_FILE_FORMATS = (".ply", ".stl", ".off")  # an OBJ's material and a GLTF's buffers live in other files
CACHED = ("vertices", "faces", "normals", "colors", "diameter", "points")  # what the cache keeps of an untextured mesh
T = TypeVar("T")


@dataclass
class ObjectModel:
    """One object as the renderer and the geometry need it, in millimetres."""

    obj_id: int
    path: Path | None  # the mesh file; None for a mesh given in memory
    vertices: np.ndarray  # (V, 3) float32, mm, model frame
    faces: np.ndarray  # (F, 3) int32
    normals: np.ndarray  # (V, 3) float32, unit vertex normals
    colors: np.ndarray  # (V, 3) float32 in [0, 1]; the texture's mean where textured
    uv: np.ndarray | None = None  # (V, 2) float32 texture coordinates, OpenGL convention (v up)
    texture: np.ndarray | None = None  # (H, W, 3) uint8, first row = top of the image
    diameter: float = 0.0  # mm, largest distance between two vertices
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))  # surface sample
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))  # (S, 4, 4), mm
    symmetries_continuous: list[dict] = field(default_factory=list)  # [{"axis": [..], "offset": [..]}]

    @property
    def is_textured(self) -> bool:
        return self.texture is not None and self.uv is not None


class PerModel(Generic[T]):
    """What a stage derives from a model (its GPU buffers, surface samples, render proxy), made once
    per ObjectModel object: keyed by the object itself, not its obj_id (two libraries may hold the
    same id in other units), and held only while the model lives; `release` frees what a dead
    model's entry holds."""

    def __init__(self, make: Callable[[ObjectModel], T], release: Callable[[T], None] | None = None):
        self._make, self._release = make, release
        self._entries: dict[int, tuple[weakref.ref, T]] = {}

    def __call__(self, model: ObjectModel) -> T:
        entry = self._entries.get(id(model))
        if entry is not None and entry[0]() is model:
            return entry[1]
        for key in [k for k, (ref, _) in self._entries.items() if ref() is None]:
            _, value = self._entries.pop(key)
            if self._release is not None:
                self._release(value)
        value = self._make(model)
        self._entries[id(model)] = (weakref.ref(model), value)
        return value


def _flatten(loaded: trimesh.Scene | trimesh.Trimesh, where: Path | str) -> trimesh.Trimesh:
    """One Trimesh from whatever trimesh.load returned (a GLB is a scene of several nodes)."""
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not meshes:
            raise InputError(where, "mesh holds no triangles")
        loaded = meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InputError(where, "mesh holds no triangles")
    return loaded


def _texture_of(mesh: trimesh.Trimesh) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """(uv, texture image, uniform colour) of a TextureVisuals mesh; Nones where absent."""
    visual = mesh.visual
    if not isinstance(visual, trimesh.visual.TextureVisuals):
        return None, None, None
    material = visual.material
    image = getattr(material, "image", None)
    if image is None:
        image = getattr(material, "baseColorTexture", None)
    colour = None
    main = getattr(material, "main_color", None)
    if main is not None:
        colour = np.asarray(main[:3], np.float32) / 255.0
    if image is None or visual.uv is None or len(visual.uv) != len(mesh.vertices):
        return None, None, colour
    try:
        texture = np.asarray(image.convert("RGB"), dtype=np.uint8)
    except OSError:  # opened, but cut short or damaged: untextured, as `_warn_unread_textures` says
        return None, None, colour
    return np.asarray(visual.uv, np.float32), texture, colour


def _mtllib(path: Path) -> str | None:
    """What an OBJ's first mtllib line names (the library trimesh reads), None where it has none or
    cannot be read (a mesh file's own check says why, when it loads)."""
    try:
        library = re.search(r"^\s*mtllib\s+(.+?)\s*$", path.read_text(errors="replace"), re.MULTILINE)
    except OSError:
        return None
    return None if library is None else library.group(1)


def _library_text(path: Path, name: str) -> str:
    """A material library's text, looked up as trimesh looks it up (its resolver, from the OBJ
    `path`'s folder); "" where it cannot be read (it names no texture)."""
    try:
        return trimesh.resolvers.FilePathResolver(path).get(name).decode(errors="replace")
    except (OSError, ValueError):
        return ""


def _texture_names(materials: str, keys: tuple[str, ...] = ("map_Kd",)) -> list[str]:
    """What follows each of `keys` in a material library's text (a texture's name, as trimesh reads
    map_Kd's: the rest of the line, options included)."""
    return re.findall(rf"^\s*(?:{'|'.join(keys)})\s+(.+?)\s*$", materials, re.MULTILINE | re.IGNORECASE)


def _warn_unread_textures(path: Path) -> None:
    """An OBJ whose material's texture (map_Kd) is missing or does not decode: trimesh drops the
    texture without a word and the mesh is drawn in its base colour, which its user should know of
    (once: a mesh loads once). The textures are looked up as trimesh looks them up, by its resolver
    from the OBJ's folder, in the material library it reads (`_mtllib`)."""
    resolver, library = trimesh.resolvers.FilePathResolver(path), _mtllib(path)
    unread = [name for name in _texture_names(_library_text(path, library) if library else "") if not _decodes(resolver, name)]
    if unread:
        log.warning("%s: texture %s (map_Kd) is missing or does not decode: drawn untextured, in its base colour",
                    path, ", ".join(unread))


def _decodes(resolver: trimesh.resolvers.FilePathResolver, name: str) -> bool:
    """Whether a texture is there and decodes whole (as `_texture_of` decodes it)."""
    try:
        with Image.open(io.BytesIO(resolver.get(name))) as image:
            image.convert("RGB")
    except Exception:  # PIL raises many types for broken files, the resolver for names outside its folder
        return False
    return True


def _vertex_colors(mesh: trimesh.Trimesh) -> np.ndarray | None:
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind in ("vertex", "face"):
        return np.asarray(visual.vertex_colors[:, :3], np.float32) / 255.0
    return None


def _extremes(points: np.ndarray, directions: int = DIAMETER_DIRECTIONS) -> np.ndarray:
    """The points that are farthest along +-u for `directions` directions u spread over the sphere
    (a golden-angle spiral): the two ends of the diameter are among them to within the spiral's
    spacing, so the largest distance between these is the diameter to within 0.25%."""
    k = np.arange(directions) + 0.5
    z = 1 - 2 * k / directions
    ring = np.sqrt(1 - z**2)
    u = np.stack([ring * np.cos(np.pi * (3 - np.sqrt(5)) * k), ring * np.sin(np.pi * (3 - np.sqrt(5)) * k), z], 1)
    ends = []
    for block in np.array_split(u, max(1, directions * len(points) // 2**22)):  # (N, block) at most 32 MB at a time
        along = points @ block.T
        ends += [along.argmax(0), along.argmin(0)]
    return points[np.unique(np.concatenate(ends))]


def diameter_of(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (as BOP's models_info), via the convex hull: exact
    among up to DIAMETER_EXACT hull vertices (all pairs), else among the hull's extremes along many
    directions (a dense convex scan, a ball or a can, has more hull vertices than pairs fit memory)."""
    from scipy.spatial import ConvexHull, QhullError
    from scipy.spatial.distance import pdist

    pts = np.asarray(vertices, np.float64)
    try:
        pts = pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):
        pass  # flat or degenerate: all vertices
    if len(pts) > DIAMETER_EXACT:
        pts = _extremes(pts)
    return float(pdist(pts).max()) if len(pts) > 1 else 0.0


def _check_units(units: str) -> None:
    if units not in UNIT_TO_MM:
        raise InputError(None, f"unknown mesh unit {units!r}: use one of {', '.join(UNIT_TO_MM)}")


def load_mesh(path: str | Path, obj_id: int = 0, units: str = DEFAULT_UNITS,
              symmetries: tuple[np.ndarray, list[dict]] | None = None) -> ObjectModel:
    """Load one mesh file into an `ObjectModel` in millimetres, with its symmetries (discrete
    (S, 4, 4) transforms in mm and continuous axes, as `read_symmetries` gives them) if known.
    An untextured mesh of a one-file format comes from the mesh cache after its first load (parsing
    a BOP model's text PLY takes most of a tenth of a second, in every process of every run)."""
    path = Path(path)
    _check_units(units)
    if not path.is_file():
        raise InputError(path, "is a folder, not a mesh file" if path.is_dir() else "mesh file not found")
    cache = _cache_file(path, units)
    arrays = read_arrays(cache) if cache is not None else None
    if arrays is None or not set(CACHED) <= arrays.keys():
        arrays = _parse(path, units)
        if cache is not None and arrays["texture"] is None:
            write_arrays(cache, **{name: arrays[name] for name in CACHED})
    return _model(arrays, obj_id, path, path, units, symmetries)


def _memory_model(mesh: trimesh.Trimesh | trimesh.Scene, obj_id: int, units: str, where: str) -> ObjectModel:
    """A mesh given in memory (the Python API's) as `load_mesh` makes a file's: the same flattening,
    scaling, checks, colours, diameter and surface sample, so that it gives the file's poses. No file:
    no mesh cache and no models_info, hence no symmetries (only evaluation needs them)."""
    return _model(_prepare(_flatten(mesh, where), units, where), obj_id, None, where, units, None)


def _model(arrays: dict, obj_id: int, path: Path | None, where: Path | str, units: str,
           symmetries: tuple[np.ndarray, list[dict]] | None) -> ObjectModel:
    """The `ObjectModel` of a mesh's arrays (`_prepare`'s, or the cache's), once its diameter is
    checked: none or an infinite one would render nothing; an implausible one is most often a mesh
    in other units than those given, which only its user can tell."""
    diameter = float(arrays["diameter"])
    if not 0 < diameter < np.inf:
        raise InputError(where, f"mesh diameter is {diameter:g} mm: an object needs vertices a finite, positive distance apart")
    lo, hi = PLAUSIBLE_DIAMETER_MM
    if not lo <= diameter <= hi:
        log.warning(
            "%s: diameter %.4g mm is implausible for unit %r (expected %g mm to %g m); check --mesh-units",
            where, diameter, units, lo, hi / 1000,
        )
    discrete, continuous = symmetries if symmetries is not None else (np.zeros((0, 4, 4)), [])
    return ObjectModel(
        obj_id=obj_id,
        path=path,
        vertices=arrays["vertices"],
        faces=arrays["faces"],
        normals=arrays["normals"],
        colors=arrays["colors"],
        uv=arrays.get("uv"),
        texture=arrays.get("texture"),
        diameter=diameter,
        points=arrays["points"],
        symmetries_discrete=np.asarray(discrete, np.float64),
        symmetries_continuous=list(continuous),
    )


def _cache_file(path: Path, units: str) -> Path | None:
    """Where the mesh cache keeps this file's mesh: named by the file's place, inode, size and time
    of change (an edited or replaced file is parsed again), for formats whose one file holds the
    whole mesh."""
    if path.suffix.lower() not in ONE_FILE_FORMATS:
        return None
    stat = path.stat()
    key = hashlib.sha1(f"{CACHE_FORMAT} {path.resolve()} {stat.st_ino} {stat.st_size} {stat.st_mtime_ns} {units}".encode()).hexdigest()
    return cache_folder(MESHES_ENV, "meshes") / f"{key}.npz"


def _check_faces(where: Path | str, faces: np.ndarray, n_vertices: int) -> None:
    """Every face must index vertices the file has, whatever its format: trimesh's OBJ and OFF
    readers refuse a face past the vertices, its PLY reader takes it (and a negative index, which
    numpy counts from the end)."""
    outside = np.flatnonzero(((faces < 0) | (faces >= n_vertices)).any(axis=1))
    if len(outside):
        face = faces[outside[0]]
        vertex = int(face[(face < 0) | (face >= n_vertices)][0])
        raise InputError(where, f"face {outside[0]} indexes vertex {vertex}, but the mesh has {n_vertices} vertices "
                               f"(0 to {n_vertices - 1})")


def _check_whole_ply(path: Path, mesh) -> None:
    """A PLY cut short still loads (trimesh reads the entries that are there) and would render with
    holes: each element's entries read against its header's count."""
    declared = getattr(mesh, "metadata", {}).get("_ply_raw") or {}
    for element in ("vertex", "face"):
        info = declared.get(element)
        columns = info.get("data") if isinstance(info, dict) else None
        if not isinstance(columns, dict) or not columns or info.get("length") is None:
            continue
        have = min(len(column) for column in columns.values())
        if have < info["length"]:
            raise InputError(path, f"the file is cut short: its header declares {info['length']} {element} entries, it holds {have}")


def _parse(path: Path, units: str) -> dict:
    """A mesh file's `_prepare`d arrays."""
    try:
        loaded = trimesh.load(path, process=False)
        _check_whole_ply(path, loaded)
        mesh = _flatten(loaded, path)
    except InputError:
        raise
    except Exception as exc:  # trimesh raises many types for broken files, in words about its own code
        raise InputError(path, f"cannot load mesh: the file is damaged, cut short or not a {path.suffix.lstrip('.').upper() or 'mesh'} "
                               f"file ({type(exc).__name__}: {exc})") from None
    arrays = _prepare(mesh, units, path)
    if arrays["texture"] is None and path.suffix.lower() == ".obj":
        _warn_unread_textures(path)
    return arrays


def _prepare(mesh: trimesh.Trimesh, units: str, where: Path | str) -> dict:
    """The arrays of an `ObjectModel` (CACHED's, and uv and texture: None where untextured), in mm,
    from a mesh as loaded (from a file, or given in memory): `where` names it in errors."""
    vertices = np.asarray(mesh.vertices, np.float32) * UNIT_TO_MM[units]
    if not np.isfinite(vertices).all():
        raise InputError(where, "mesh has non-finite vertex coordinates")
    _check_faces(where, mesh.faces, len(vertices))
    uv, texture, colour = _texture_of(mesh)
    colors = _vertex_colors(mesh)
    if colors is None:
        if texture is not None:
            colors = np.broadcast_to(texture.reshape(-1, 3).mean(0) / 255.0, vertices.shape)
        else:
            colors = np.broadcast_to(colour if colour is not None else DEFAULT_GREY, vertices.shape)
    scaled = trimesh.Trimesh(vertices=vertices, faces=mesh.faces, process=False)
    points, _ = trimesh.sample.sample_surface(scaled, N_SURFACE_POINTS, seed=0)
    return {
        "vertices": np.ascontiguousarray(vertices),
        "faces": np.ascontiguousarray(mesh.faces, dtype=np.int32),
        "normals": np.ascontiguousarray(scaled.vertex_normals, dtype=np.float32),
        "colors": np.ascontiguousarray(colors, np.float32),
        "diameter": np.float64(diameter_of(vertices)),
        "points": np.asarray(points, np.float32),
        "uv": uv,
        "texture": texture,
    }


def _bop_id(file: Path) -> int | None:
    """The obj_id of a mesh file by its BOP name (obj_000005.ply is 5); None for another name."""
    match = BOP_NAME.match(file.stem)
    return int(match.group(1)) if match and file.suffix.lower() in MESH_SUFFIXES else None


def _given_entries(meshes: Mapping[int, Any]) -> tuple[dict[int, Path], dict[int, trimesh.Trimesh | trimesh.Scene]]:
    """A mapping's entries, checked, as (obj_id -> mesh file, obj_id -> mesh given in memory)."""
    if not meshes:
        raise InputError(None, "meshes is empty: give at least one {obj_id: mesh}")
    paths: dict[int, Path] = {}
    in_memory: dict[int, trimesh.Trimesh | trimesh.Scene] = {}
    for key, mesh in meshes.items():
        if not isinstance(key, numbers.Integral) or isinstance(key, bool) or key < 0:
            raise TypeError(f"meshes' keys must be obj_ids (whole numbers, 0 or more), not {key!r}")
        if isinstance(mesh, MESH_OBJECTS):
            in_memory[int(key)] = mesh
        elif isinstance(mesh, (str, os.PathLike)):
            paths[int(key)] = Path(mesh)
        else:
            raise TypeError(f"meshes[{key}] must be a trimesh.Trimesh or a mesh file's path, not {type(mesh).__name__}")
    return paths, in_memory


MTL_MAPS = ("map_Ka", "map_Kd", "map_Ks", "map_Ns", "map_d", "map_bump", "bump", "disp", "decal", "norm", "map_Pr", "map_Pm")


def referenced_files(mesh: Path) -> list[Path]:
    """The files a mesh file names for its loader to read: an OBJ's material libraries (its mtllib's
    words) and the textures they name (the last word of each map line: the name after any options),
    looked up from the OBJ's folder as trimesh looks them up, and a PLY's TextureFile comment. Inputs
    as much as the mesh is (an output that overwrote a texture would strip the mesh of it the next run)."""
    suffix = mesh.suffix.lower()
    if suffix == ".obj":
        libraries = (_mtllib(mesh) or "").split()
        textures = [rest.split()[-1] for name in libraries for rest in _texture_names(_library_text(mesh, name), MTL_MAPS)]
        return [mesh.parent / name for name in libraries + textures]
    if suffix == ".ply":
        return [mesh.parent / name for name in _ply_texture_files(mesh)]
    return []


def _ply_texture_files(path: Path) -> list[str]:
    """The files a PLY's header names in `comment TextureFile` lines (unreadable: none)."""
    names = []
    try:
        with open(path, "rb") as f:
            for raw in f:
                line = raw.decode("utf-8", "replace").strip()
                if line == "end_header":
                    break
                if line.startswith("comment TextureFile "):
                    names.append(line[len("comment TextureFile "):].strip())
    except OSError:
        return []
    return [name for name in names if name]


class MeshLibrary:
    """The meshes of one folder, of one mesh file, or of a mapping {obj_id: trimesh mesh or mesh
    file} (the Python API's), indexed by obj_id and loaded on first use, all in `units`. `folder`
    is the folder or file they were given as, which messages name (None for a mapping)."""

    def __init__(self, source: str | Path | Mapping[int, Any], units: str = DEFAULT_UNITS):
        _check_units(units)
        self.units = units
        self.names: dict[int, str] = {}
        self.in_memory: dict[int, trimesh.Trimesh | trimesh.Scene] = {}
        self.symmetries: dict[int, tuple[np.ndarray, list[dict]]] = {}
        self._cache: dict[int, ObjectModel] = {}
        if isinstance(source, Mapping):
            self.folder = None
            self.paths, self.in_memory = _given_entries(source)
        else:
            self.folder = Path(source)
            self.paths, self.names = self._read_given()
            info_path = self._home() / "models_info.json"
            if info_path.is_file():  # checked now, not when a mesh loads
                self.symmetries = read_symmetries(info_path)

    def _read_given(self) -> tuple[dict[int, Path], dict[int, str]]:
        """The folder's or the single file's obj_id -> mesh file and obj_id -> name."""
        if self.folder.is_dir():
            return self._read_folder()
        if self.folder.is_file():
            return {self._single_file_id(): self.folder}, {}
        kind = "file" if self.folder.suffix.lower() in MESH_SUFFIXES else "folder"
        raise InputError(self.folder, f"mesh {kind} not found")

    def _single_file_id(self) -> int:
        """A single mesh file's obj_id: that of its BOP name, as in a folder (without the folder's
        objects.json its name is all there is to number it by)."""
        obj_id = _bop_id(self.folder)
        if obj_id is None:
            raise InputError(self.folder, f"a single mesh file must be named {BOP_FILES} for its obj_id "
                                          f"(obj_000005.ply is 5): rename it, or give its folder with an {MAPPING_FILE}")
        return obj_id

    def _read_folder(self) -> tuple[dict[int, Path], dict[int, str]]:
        """obj_id -> mesh file, and obj_id -> name (its file's stem) for the objects that objects.json
        maps: a name the user chose, which pictures show (BOP names say nothing more than the id)."""
        paths: dict[int, Path] = {}
        names: dict[int, str] = {}
        twice: dict[int, Path] = {}  # obj_id -> a second BOP-named mesh of it
        for file in sorted(self.folder.iterdir()):
            obj_id = _bop_id(file)
            if obj_id is not None:
                if obj_id in paths:
                    twice[obj_id] = file
                paths.setdefault(obj_id, file)
        mapping_path = self.folder / MAPPING_FILE
        if mapping_path.is_file():
            mapping = read_json(mapping_path)
            if not isinstance(mapping, dict):
                raise InputError(mapping_path, 'expected an object {"obj_id": "file name", ...}')
            for key, name in mapping.items():
                if not str(key).isdigit() or not isinstance(name, str):
                    raise InputError(mapping_path, f'entry {key!r}: expected "obj_id": "file name"')
                paths[int(key)] = self.folder / name
                names[int(key)] = Path(name).stem
        if not paths:
            raise InputError(self.folder, f"no meshes found: expected {BOP_FILES} files or {MAPPING_FILE}")
        for obj_id, other in twice.items():
            if obj_id not in names:  # objects.json, which says which file, did not settle it
                log.warning("%s: obj_id %d has two meshes, %s and %s: %s is used", self.folder, obj_id,
                            paths[obj_id].name, other.name, paths[obj_id].name)
        return paths, names

    @property
    def folders(self) -> list[Path]:
        """The folders the meshes lie in: the one they were given in, and each mesh file's own."""
        if self.folder is None:
            return sorted({p.parent for p in self.paths.values()})
        return sorted({self._home(), *(p.parent for p in self.paths.values())})

    @property
    def side_files(self) -> list[Path]:
        """The files read besides the meshes: those the meshes name (`referenced_files`: an OBJ's
        materials and textures), and models_info.json and objects.json where they would be. No
        output may overwrite any of them."""
        around = {f for mesh in self.paths.values() for f in referenced_files(mesh)}
        if self.folder is not None:
            around |= {self._home() / "models_info.json", self._home() / MAPPING_FILE}
        return sorted(around)

    @property
    def input_files(self) -> list[Path]:
        """Every file the meshes are read from (the meshes and their `side_files`): no output may be one."""
        return [*self.paths.values(), *self.side_files]

    def _home(self) -> Path:
        """The folder the meshes were given in (a single file's own folder)."""
        return self.folder if self.folder.is_dir() else self.folder.parent

    @property
    def obj_ids(self) -> list[int]:
        return sorted({*self.paths, *self.in_memory})

    def __contains__(self, obj_id: int) -> bool:
        return obj_id in self.paths or obj_id in self.in_memory

    def get(self, obj_id: int) -> ObjectModel:
        if obj_id not in self:
            raise InputError(self.folder, f"obj_id {obj_id} has no mesh (have {self.obj_ids})")
        if obj_id not in self._cache:
            self._cache[obj_id] = self._load(obj_id)
        return self._cache[obj_id]

    def _load(self, obj_id: int) -> ObjectModel:
        if obj_id in self.in_memory:
            return _memory_model(self.in_memory[obj_id], obj_id, self.units, f"meshes[{obj_id}]")
        return load_mesh(self.paths[obj_id], obj_id, self.units, self.symmetries.get(obj_id))
