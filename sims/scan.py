"""Scans in HM3D's file layout: the mesh in habitat's frame, the semantic mesh's colours read as
the object ids of ``NAME.semantic.txt``, both as triangles for the ray casters.

HM3D ships ``NAME.basis.glb`` (textured; the raw file is Z-up and habitat turns it Y-up: its
dataset config says up [0, 0, 1], front [0, 1, 0]) and ``NAME.semantic.glb``, whose texel or
vertex colours mark objects with the colours that ``NAME.semantic.txt`` lists: a header line,
then ``id,HEXCOLOUR,"name",region`` per object, where a name may hold commas
(``../shared/reference/CALIBRATION.md`` section 4).

Frames: habitat's is +Y up, metres; the simulator's is MuJoCo's, +z up: (x, -z, y)_habitat
(``sims.export.habitat_to_mujoco``). A Z-up file read as its dataset config turns it is, in
the simulator's frame, the file's own coordinates.
"""
from __future__ import annotations

import csv
import dataclasses
import gzip
import json
from pathlib import Path

import jax
import numpy as np

from sims import episodes as ep_lib
from sims import export, mesh_scene
from sims.export import habitat_to_mujoco
from sims.house import CATEGORIES, House
from sims.mesh_scene import file_error, read_mesh
from sims.trirender import TriMesh

UPS = ("y", "z", "auto")


def file_up(path, up: str = "auto") -> str:
    """The file's up axis: ``up``, or for "auto" z for HM3D's ``*.basis.glb`` and y (glTF's
    convention) for anything else."""
    if up not in UPS:
        raise ValueError(f"bad up axis {up!r}: expected one of {', '.join(UPS)}")
    if up != "auto":
        return up
    return "z" if str(path).lower().endswith(".basis.glb") else "y"


def to_simulator(points, up: str) -> np.ndarray:
    """(..., 3) file coordinates -> the simulator's z-up frame, m."""
    return np.asarray(points, np.float64) if up == "z" else habitat_to_mujoco(points)


def read_semantic_txt(path) -> dict[int, tuple[int, str, int]]:
    """{RGB colour as 0xRRGGBB: (object id, name, region)} of a ``.semantic.txt`` file (the
    header line skipped). ValueError naming the file and line on a malformed row."""
    path = Path(path)
    if not path.is_file():
        file_error(path, "semantic table not found")
    table = {}
    with open(path, newline="") as f:
        rows = csv.reader(f)
        next(rows, None)  # the header
        for n, row in enumerate(rows, start=2):
            if not row:
                continue
            try:
                obj, colour, name, region = int(row[0]), int(row[1], 16), row[2], int(row[3])
            except (ValueError, IndexError):
                file_error(path, f"line {n}: want id,HEXCOLOUR,\"name\",region, got {row!r}")
            if obj <= 0 or not 0 <= colour <= 0xFFFFFF:
                file_error(path, f"line {n}: bad id {row[0]!r} or colour {row[1]!r}")
            table[colour] = (obj, name, region)
    if not table:
        file_error(path, "the semantic table lists no object")
    return table


def load_scan(mesh_path, up: str = "auto") -> TriMesh:
    """The scan's triangles in the simulator's frame with their colours (ids all 0)."""
    tri, rgb, _ = read_mesh(mesh_path)
    tri = to_simulator(tri, file_up(mesh_path, up)).astype(np.float32)
    n = len(tri)
    return TriMesh(tri=tri, inst=np.zeros(n, np.int32), rgb=rgb.astype(np.float32),
                   valid=np.ones(n, bool))


def load_textured_scan(mesh_path, up: str = "auto") -> tuple:
    """The scan as ``sims.bvh.build`` takes a textured scene: (tri (T, 3, 3) in the simulator's
    frame, inst (T,) zeros, rgb (T, 3), uv (T, 3, 2), tex (T,), images), so that the BVH
    caster colours each hit from its texture at the hit's uv."""
    tri, rgb, _, (uv, tex, images) = read_mesh(mesh_path, textures=True)
    tri = to_simulator(tri, file_up(mesh_path, up)).astype(np.float32)
    return (tri, np.zeros(len(tri), np.int32), rgb.astype(np.float32), uv, tex, images)


def load_semantic_scan(semantic_mesh, table_path, up: str = "auto") -> TriMesh:
    """The semantic mesh's triangles in the simulator's frame, each with the object id its
    colour has in the table (0 for a colour the table does not list)."""
    table = read_semantic_txt(table_path)
    tri, rgb, _ = read_mesh(semantic_mesh)
    code = np.round(rgb * 255.0).astype(np.int64) @ np.array([1 << 16, 1 << 8, 1])
    lookup = {c: obj for c, (obj, _, _) in table.items()}
    ids = np.array([lookup.get(int(c), 0) for c in code], np.int32)
    tri = to_simulator(tri, file_up(semantic_mesh, up)).astype(np.float32)
    return TriMesh(tri=tri, inst=ids, rgb=rgb.astype(np.float32), valid=np.ones(len(tri), bool))


def split_triangles(tri: np.ndarray, max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Each triangle (T, 3, 3) split at its edge midpoints into 4, again and again, until no
    edge is longer than ``max_edge`` m (a scan's small, even triangles from a box house's
    large ones). Returns (triangles (T', 3, 3), the index of each one's source triangle)."""
    done, source = [], []
    todo, src = np.asarray(tri, np.float64), np.arange(len(tri))
    while len(todo):
        edge = np.linalg.norm(todo - np.roll(todo, 1, axis=1), axis=-1).max(axis=1)
        small = edge <= max_edge
        done.append(todo[small])
        source.append(src[small])
        a, b, c = (todo[~small][:, k] for k in range(3))
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        todo = np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c),
                                                       (ab, bc, ca))])
        src = np.tile(src[~small], 4)
    return np.concatenate(done).astype(np.float32), np.concatenate(source)


def beside(mesh_path) -> tuple[Path | None, Path | None]:
    """(NAME.semantic.glb, NAME.semantic.txt) next to ``NAME[.basis].glb`` where they exist."""
    path = Path(mesh_path)
    stem = path.name
    for suffix in (".basis.glb", ".glb", ".gltf", ".obj"):
        if stem.lower().endswith(suffix):
            stem = stem[: -len(suffix)]
            break
    glb, txt = path.with_name(stem + ".semantic.glb"), path.with_name(stem + ".semantic.txt")
    return (glb if glb.is_file() else None), (txt if txt.is_file() else None)


SEMANTIC_HEADER = "HM3D Semantic Annotations"


def object_colour(instance: int) -> int:
    """The semantic mesh's 0xRRGGBB colour of instance id ``instance`` (> 0; an int or an int64
    array): distinct for every id below 2^24, never black, which marks structure."""
    return (instance * 0x9E3779) % 0xFFFFFF + 1  # a stride coprime with 2^24 - 1 spreads them


STOREY_SLAB = 0.3  # m: from a storey's ceiling top to the floor above (slab and services)


def storey_height(houses) -> float:
    """The height, m, at which one house of ``houses`` stands on the one below: its tallest
    box (the ceiling) and ``STOREY_SLAB`` above it, rounded up to 0.1 m, so that the ceiling
    below lies beyond the floor band (``mesh_scene.FLOOR_BAND``) of the floor above."""
    top = max(float(np.max((h.box_pos + h.box_half)[np.asarray(h.box_valid, bool), 2]))
              for h in houses)
    return float(np.ceil((top + STOREY_SLAB) * 10.0 - 1e-6) / 10.0)


def _storey_offsets(houses) -> tuple[list, list]:
    """(instance id offsets, room id offsets) of each storey: storey k's objects and rooms
    follow those of the storeys below it."""
    obj = np.cumsum([0] + [len(h.obj_valid) for h in houses])[:-1]
    room = np.cumsum([0] + [len(h.room_valid) for h in houses])[:-1]
    return [int(v) for v in obj], [int(v) for v in room]


def write_scan(house: House | list, out_dir, name: str, max_edge: float = 0.0) -> dict:
    """A procedural house as a scan in HM3D's layout, Z-up as HM3D's raw files are (the
    simulator's frame as it is):

      * ``NAME.basis.glb``: the house's boxes as triangles with their colours (vertex colours:
        HM3D's textures are not made here), each split until no edge is longer than
        ``max_edge`` m (0: 12 triangles a box), so that a scan's triangle count and sizes can
        be had from any house;
      * ``NAME.semantic.glb``: the same triangles, each object's in its own colour
        (``object_colour``), structure black;
      * ``NAME.semantic.txt``: the header line, then ``id,HEXCOLOUR,"category",room`` for every
        object, id its instance id (object index + 1, as the box renderer's frames give it).

    A list of houses is a scan of several storeys: house k stands at k * ``storey_height``
    with its object ids and rooms after those of the houses below (``_storey_offsets``).

    Returns {"mesh", "semantic_mesh", "semantic_table": path}.
    """
    import trimesh

    houses = [house] if isinstance(house, House) else list(house)
    rise = storey_height(houses)
    obj_off, room_off = _storey_offsets(houses)
    tri, rgba, inst = [], [], []
    for k, h in enumerate(houses):
        for _, t, c, i in mesh_scene._house_parts(h):
            tri.append(t + np.array([0.0, 0.0, k * rise]))
            rgba.append(c)
            inst.append(np.full(len(t), i + obj_off[k] if i > 0 else 0))
    tri, rgba, inst = np.concatenate(tri), np.concatenate(rgba), np.concatenate(inst)
    if max_edge > 0:
        tri, src = split_triangles(tri, max_edge)
        rgba, inst = rgba[src], inst[src]
    code = np.where(inst > 0, object_colour(inst.astype(np.int64)), 0)
    labels = np.stack([(code >> 16) & 255, (code >> 8) & 255, code & 255,
                       np.full_like(code, 255)], -1).astype(np.uint8)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = dict(mesh=out / f"{name}.basis.glb", semantic_mesh=out / f"{name}.semantic.glb",
                 semantic_table=out / f"{name}.semantic.txt")
    vertices = tri.reshape(-1, 3).astype(np.float32)
    faces = np.arange(len(vertices)).reshape(-1, 3)
    for key, colours in (("mesh", rgba), ("semantic_mesh", labels)):
        mesh = trimesh.Trimesh(vertices, faces, process=False,
                               vertex_colors=np.repeat(colours, 3, axis=0))
        mesh.export(str(paths[key]), file_type="glb")
    lines = [SEMANTIC_HEADER]
    for k, h in enumerate(houses):
        for o in np.flatnonzero(h.obj_valid):
            category = CATEGORIES[int(h.obj_category[o])]
            ident = int(o) + 1 + obj_off[k]
            lines.append(f'{ident},{object_colour(ident):06X},"{category}",'
                         f'{int(h.obj_room[o]) + room_off[k]}')
    paths["semantic_table"].write_text("\n".join(lines) + "\n")
    return paths


def storeys_dataset(docs: list, houses, scene: str) -> dict:
    """One habitat episode file over a scan of storeys (``write_scan`` of ``houses``) from
    each storey's own (``docs[k]``, ``sims.export.habitat_dataset`` of house k): positions
    raised by the storey's height, object and room ids offset as the scan's, every episode in
    scene ``scene`` (its id), a category's instances of all storeys under one goal key (as a
    multi-storey HM3D scene lists them)."""
    rise = storey_height(houses)
    obj_off, room_off = _storey_offsets(houses)

    def up(position, k):
        return [position[0], position[1] + k * rise, position[2]]

    episodes, goals = [], {}
    for k, doc in enumerate(docs):
        for ep in doc["episodes"]:
            info = dict(ep["info"], closest_goal_object_id=ep["info"]["closest_goal_object_id"]
                        + obj_off[k],
                        goal_object_ids=[o + obj_off[k] for o in ep["info"]["goal_object_ids"]])
            episodes.append(dict(ep, scene_id=scene, start_position=up(ep["start_position"], k),
                                 info=info))
        for records in doc["goals_by_category"].values():
            category = records[0]["object_category"]
            goals.setdefault(f"{Path(scene).name}_{category}", []).extend(
                dict(g, position=up(g["position"], k), object_id=g["object_id"] + obj_off[k],
                     object_name_id=g["object_name_id"] + obj_off[k],
                     object_name=f"{category}_{g['object_id'] + obj_off[k]}",
                     room_id=g["room_id"] + room_off[k],
                     view_points=[dict(v, agent_state=dict(v["agent_state"],
                                                           position=up(v["agent_state"]
                                                                       ["position"], k)))
                                  for v in g["view_points"]])
                for g in records)
    return dict(docs[0], episodes=episodes, goals_by_category=goals)


def export_scan(seed: int, out_dir, split: str = "hm3d-like", max_edge: float = 0.0,
                cfg: ep_lib.EpisodeConfig = ep_lib.EpisodeConfig(), storeys: int = 1) -> dict:
    """``sims.export.export_world``'s files of house 0 of (split, seed) and the same house as a
    scan in HM3D's layout beside them (``write_scan``, named as the episodes' scene: e.g.
    ``house_00000.basis.glb``): one house that runs as boxes and as a scan. Returns the paths
    of both.

    ``storeys`` > 1: the scan stacks houses 0, 1, ... of (split, seed), and the episode file
    holds every storey's episodes, each on its own floor (``storeys_dataset``); the box-world
    files stay house 0's."""
    if storeys < 1:
        raise ValueError(f"storeys must be at least 1, got {storeys}")
    cfg = cfg.for_split(split)
    eps = ep_lib.make_episodes(split, seed, range(storeys), cfg)
    paths = export.write_world(eps, out_dir, cfg)
    houses = [jax.tree.map(lambda v, k=k: np.asarray(v[k]), eps.houses) for k in range(storeys)]
    if storeys > 1:
        with gzip.open(paths["episodes"], "wt") as f:
            json.dump(storeys_dataset([export.habitat_dataset(eps, k, cfg)
                                       for k in range(storeys)], houses,
                                      ep_lib.scene_id(split, int(eps.house_ids[0]))), f)
    name = ep_lib.scene_name(int(eps.house_ids[0]))
    return {**paths, **write_scan(houses if storeys > 1 else houses[0], out_dir, name, max_edge)}


SCAN_SPEC = mesh_scene.SceneSpec(max_triangles=None, max_boxes=None, max_objects=None)


def load_scan_scene(mesh_path, spec: mesh_scene.SceneSpec = SCAN_SPEC,
                    up: str = "auto") -> mesh_scene.MeshScene:
    """A scan in HM3D's layout as the episode loop's MeshScene: the geometry and colours of
    ``mesh_path``, each triangle's object from ``NAME.semantic.glb``'s colour and
    ``NAME.semantic.txt`` beside it, an object's category its table name where that names one
    of ``CATEGORIES`` (with spaces for underscores or the other way: "tv monitor"). The
    layout gives regions but no room types or extents: the scene is one room of
    ``mesh_scene.DEFAULT_ROOM_TYPE`` over its footprint. Objects whose names are no category
    are structure. The floor is ``spec.floor_height``'s (``load_scan_floors``: others).

    The semantic mesh must hold the scan's triangles in the scan's order (as
    ``write_scan`` writes them), since ids pass from triangle to triangle of the same index.
    A textured scan keeps its textures (``MeshScene.textures``), which the loop's BVH caster
    samples. ValueError naming the file otherwise, or where the semantic files are missing.
    """
    return load_scan_floors(mesh_path, [None], spec, up)[0]


def load_scan_floors(mesh_path, near, spec: mesh_scene.SceneSpec = SCAN_SPEC,
                     up: str = "auto") -> list[mesh_scene.MeshScene]:
    """The scan (read once, as ``load_scan_scene`` reads it) as one MeshScene per floor: the
    floor of ``near[k]`` is the scan's floor surface nearest that height (``floor_surface``;
    habitat's y, m: e.g. the height of an episode's start on the navmesh), or
    ``spec.floor_height`` for None. Every floor keeps the whole scan's triangles and objects
    (a stairwell shows the storey above); its obstacles, floor cells and so its navigable grid
    are its own."""
    sem_glb, sem_txt = beside(mesh_path)
    if sem_glb is None or sem_txt is None:
        file_error(mesh_path, "no NAME.semantic.glb and NAME.semantic.txt beside it (or give "
                              "--semantics, the project's annotation JSON)")
    up = file_up(mesh_path, up)  # the semantic mesh shares the scan's frame
    tri, _, rgb, uv, tex, images = load_textured_scan(mesh_path, up)
    labels = load_semantic_scan(sem_glb, sem_txt, up)
    if tri.shape != labels.tri.shape or not np.allclose(tri, labels.tri, atol=1e-5):
        file_error(sem_glb, "its triangles are not the scan's, in the scan's order: object ids "
                            "pass from a semantic triangle to the scan's of the same index")
    category = {}
    for obj, name, _ in read_semantic_txt(sem_txt).values():
        word = name.strip().lower()
        for key in (word, word.replace(" ", "_"), word.replace("_", " ")):
            if key in CATEGORIES:
                category[obj] = CATEGORIES.index(key)
                break
    ids = np.where(np.isin(labels.inst, list(category)), labels.inst, 0)
    # each object's faces one range: the objects by id, then the structure
    present = sorted(int(i) for i in np.unique(ids) if i > 0)
    rank = np.where(ids > 0, ids, np.iinfo(np.int32).max)
    order = np.argsort(rank, kind="stable")
    objects = []
    for obj in present:
        lo, hi = np.searchsorted(rank[order], [obj, obj + 1])
        objects.append((obj, category[obj], int(lo), int(hi), None))
    textures = (uv[order], tex[order], images) if (tex >= 0).any() else None
    tri = tri[order].astype(np.float64)
    floors = [spec if h is None else
              dataclasses.replace(spec, floor_height=floor_surface(tri, h)) for h in near]
    return [mesh_scene.scene_of(tri, rgb[order], [], objects, {}, f, mesh_path, sem_txt,
                                textures) for f in floors]


FLOOR_GAP = 1.0  # m: starts closer in height than this stand on one floor (a storey is ~3 m)
FLOOR_SEARCH = 0.3  # m: how far from a start's height its floor surface is looked for


def floor_levels(heights, gap: float = FLOOR_GAP) -> tuple[np.ndarray, np.ndarray]:
    """Episode starts grouped by floor: sorted heights (habitat's y, m) split where two
    neighbours lie more than ``gap`` apart. Returns (the median height of each floor (F,),
    each start's floor (N,) int)."""
    h = np.asarray(heights, np.float64)
    order = np.argsort(h, kind="stable")
    group = np.concatenate([[0], np.cumsum(np.diff(h[order]) > gap)])
    floor = np.empty(len(h), np.int64)
    floor[order] = group
    levels = np.array([np.median(h[floor == k]) for k in range(int(group[-1]) + 1 if len(h) else 0)])
    return levels, floor


def floor_surface(tris, near: float, search: float = FLOOR_SEARCH) -> float:
    """The height (z, m) of the floor surface nearest ``near``: the area-weighted median
    height of the upward faces (``mesh_scene.FLOOR_NORMAL``; counter-clockwise seen from
    above, glTF's front faces, so that a ceiling's underside does not count) whose centres
    lie within ``search`` of it; ``near`` itself where there are none (a start's height on
    the navmesh is its floor's, up to a few cm). tris: (T, 3, 3) simulator frame."""
    tris = np.asarray(tris, np.float64)
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    area = np.linalg.norm(n, axis=1)
    z = tris[..., 2].mean(1)
    pick = (n[:, 2] >= mesh_scene.FLOOR_NORMAL * np.maximum(area, 1e-12)) & (
        np.abs(z - near) <= search)
    if not pick.any():
        return float(near)
    z, w = z[pick], area[pick]
    order = np.argsort(z, kind="stable")
    cum = np.cumsum(w[order])
    return float(z[order][np.searchsorted(cum, 0.5 * cum[-1])])
