"""Mesh scenes: a GLB / OBJ scene plus a semantic annotation file as fixed-capacity arrays.

``load_mesh_scene(mesh_path, semantics_path, spec)`` reads the mesh with trimesh (every node of
the scene graph with its world transform; nodes in sorted name order, faces in file order),
converts habitat's y-up frame to MuJoCo's z-up one, and returns a ``MeshScene``:
  * ``mesh``: a ``TriMesh`` for ``sims.trirender.render_mesh`` (colour, instance id per triangle);
  * ``house``: a ``House`` whose box slots are the collision boxes of ``sims.occupancy`` (instance
    0, spanning the agent's height band), with the annotation's rooms and objects; it plugs into
    ``sims.world.World`` (collisions), ``sims.navgrid.navigable`` and the simulated backends;
  * ``occupancy``: the obstacle grid the boxes were merged from.

Frames: the mesh and the annotation are in habitat's frame (y up); MuJoCo = (x, -z, y)_habitat
(``sims.export.habitat_to_mujoco``), then z is shifted so that habitat's y = ``floor_height`` is
the floor z = 0. The scene is that floor: faces in the agent's height band above it are
obstacles, and so is every cell without floor under it (an upward face within ``FLOOR_BAND``
of z = 0): a stairwell, a void over the storey below, the ground outside. A scan of several
storeys is one scene per floor (``sims.scan.load_scan_floors``).

Annotation file (JSON, written by ``write_house_mesh`` for procedural houses)::

  {"format": "ofjax-semantics-1",
   "rooms": [{"id": 0, "type": "bedroom", "min": [x, y, z], "max": [x, y, z]}],
   "objects": [{"id": 1, "category": "chair", "node": "0014_chair_1", "faces": [0, 48],
                "room": 0}]}

``rooms`` is optional (absent: one "hallway" room over the scene's footprint); ``min`` / ``max``
are a room's box in the mesh frame, only its floor footprint is used; ``type`` is one of
``ROOM_TYPES``. Each object names a scene-graph node (``node``) and optionally a half-open range
of that node's faces (``faces``, default all of them), a ``category`` of ``CATEGORIES`` and a
``room`` id (default: the room holding the object's centre). ``id`` is the annotation's own
object id (habitat's ``object_id``); object k of the list gets instance id k + 1 in rendered
frames. Unannotated faces are structure (instance 0).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from sims import occupancy
from sims.export import habitat_to_mujoco, mujoco_to_habitat
from sims.house import CATEGORIES, ROOM_TYPES, House, HouseSpec, empty_house
from sims.mjcf import agent_body, box_geoms, fmt
from sims.navgrid import NavGridConfig
from sims.trirender import MAX_TRIANGLES, TriMesh

FORMAT = "ofjax-semantics-1"
MESH_SUFFIXES = (".glb", ".gltf", ".obj")
DEFAULT_ROOM_TYPE = "hallway"
FLOOR_BAND = 0.1  # m: an upward face within this of the floor's height is floor (scans are rough)
FLOOR_NORMAL = 0.9  # the least z component of a floor face's unit normal (slopes up to ~25 deg)


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """Static capacities and the collision band of mesh scenes.

    Attributes:
      max_triangles: T triangle slots (at most ``sims.trirender.MAX_TRIANGLES``, the
        brute-force caster's capacity); None: as many as the file has (``sims.bvh`` renders
        any count).
      max_boxes, max_rooms, max_objects: the House capacities (G, R, O); None for boxes or
        objects: as many as the scene has.
      cell: occupancy cell side, m.
      z_lo, z_hi: the agent's height band, m: faces reaching into it are obstacles, and the
        collision boxes span it (the floor slab stays below z_lo, the agent's capsule
        spans 0.05-0.88 m).
      floor_height: habitat y of the floor top in the mesh file, m (becomes z = 0).
    """

    max_triangles: int | None = 4096
    max_boxes: int | None = 256
    max_rooms: int = 8
    max_objects: int | None = 32
    cell: float = 0.05
    z_lo: float = 0.02
    z_hi: float = 0.88
    floor_height: float = 0.0

    def __post_init__(self):
        if self.max_triangles is not None and self.max_triangles > MAX_TRIANGLES:
            raise ValueError(f"SceneSpec.max_triangles {self.max_triangles} exceeds the "
                             f"renderer's {MAX_TRIANGLES}")

    @property
    def house_spec(self) -> HouseSpec:
        return HouseSpec(max_boxes=self.max_boxes, max_rooms=self.max_rooms,
                         max_objects=self.max_objects)


@dataclasses.dataclass(frozen=True)
class MeshScene:
    """One mesh scene (NumPy arrays).

    Attributes:
      mesh: TriMesh with T = spec.max_triangles slots, MuJoCo frame.
      house: House of spec.house_spec (box slots = collision boxes, rooms, objects, bounds).
      occupancy: (Hc, Wc) bool obstacle cells of side spec.cell from house.bounds[:2] (an
        obstacle in the height band or no floor).
      object_ids: annotation ``id`` of each object slot (len = number of objects).
      nodes: {node name: (first face, face count)} in the concatenated face order.
      spec: the SceneSpec it was loaded with.
      textures: None, or (uv (T, 3, 2) float32, tex (T,) int32 index into images, -1 for
        none, images: list of (h, w, 3) uint8) for the mesh's slots: a textured scan, which
        the BVH caster colours from its texture at each hit's uv (``sims.bvh.build``).
    """

    mesh: TriMesh
    house: House
    occupancy: np.ndarray
    object_ids: tuple
    nodes: dict
    spec: SceneSpec
    textures: tuple | None = None


def file_error(path, what: str):
    """Raises the ValueError of a bad input file: '{path}: {what}'."""
    raise ValueError(f"{path}: {what}")


def _face_colours(geom) -> np.ndarray:
    """(F, 3) float colours in [0, 1] of a trimesh mesh (trimesh samples textures per vertex)."""
    visual = geom.visual
    if visual.kind == "texture":  # the texture at each vertex, averaged over the face
        vertex = np.asarray(visual.to_color().vertex_colors, np.float64)[:, :3]
        return vertex[np.asarray(geom.faces)].mean(axis=1) / 255.0
    return np.asarray(visual.face_colors, np.float64)[:, :3] / 255.0


def _face_texture(geom, images: list):
    """(uv (F, 3, 2), tex (F,)) of a trimesh mesh's faces: its texture coordinates and the
    index in ``images`` of its base colour image (appended there if new), or tex -1 where it
    has none."""
    visual, n = geom.visual, len(geom.faces)
    image, uv = None, getattr(visual, "uv", None)
    if visual.kind == "texture" and uv is not None:
        material = visual.material
        image = getattr(material, "baseColorTexture", None) or getattr(material, "image", None)
    if image is None:
        return np.zeros((n, 3, 2), np.float32), np.full(n, -1, np.int32)
    array = np.asarray(image.convert("RGB"), np.uint8)
    key = next((k for k, im in enumerate(images) if im is array or (
        im.shape == array.shape and np.array_equal(im, array))), None)
    if key is None:
        images.append(array)
        key = len(images) - 1
    return (np.asarray(uv, np.float32)[np.asarray(geom.faces)],
            np.full(n, key, np.int32))


def read_mesh(path, textures: bool = False):
    """Triangles of a GLB / glTF / OBJ file in the file's own frame.

    Returns:
      tris (F, 3, 3) float64 world vertices of every node's faces (node transforms applied,
      nodes in sorted name order), rgb (F, 3) float64 in [0, 1] (a textured face's colour
      sampled at its corners), nodes {name: (start, count)}; with ``textures`` also
      (uv (F, 3, 2), tex (F,) int32 into images, -1 for none, images [(h, w, 3) uint8]) as
      ``sims.bvh.build`` takes them.
    """
    import trimesh  # only mesh scenes need it

    path = Path(path)
    if not path.is_file():
        file_error(path, "mesh file not found")
    if path.suffix.lower() not in MESH_SUFFIXES:
        file_error(path, f"unknown mesh format {path.suffix!r}; expected one of {MESH_SUFFIXES}")
    # OBJ: one geometry per `o` object, as the scene graph nodes of a GLB
    extra = {"split_objects": True} if path.suffix.lower() == ".obj" else {}
    try:
        scene = trimesh.load(str(path), force="scene", process=False, **extra)
    except Exception as e:  # trimesh raises many types on malformed files
        file_error(path, f"cannot read mesh ({type(e).__name__}: {e})")
    tris, rgbs, nodes, start = [], [], {}, 0
    uvs, texs, images = [], [], []
    for name in sorted(scene.graph.nodes_geometry):
        transform, geom_name = scene.graph[name]
        geom = scene.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue  # points and lines are not surfaces
        v = np.asarray(geom.vertices, np.float64) @ transform[:3, :3].T + transform[:3, 3]
        tris.append(v[np.asarray(geom.faces)])
        rgbs.append(_face_colours(geom))
        if textures:
            uv, tex = _face_texture(geom, images)
            uvs.append(uv)
            texs.append(tex)
        nodes[name] = (start, len(geom.faces))
        start += len(geom.faces)
    if start == 0:
        file_error(path, "the mesh has no triangle faces")
    out = (np.concatenate(tris), np.concatenate(rgbs), nodes)
    return out + ((np.concatenate(uvs), np.concatenate(texs), images),) if textures else out


def require_field(path, rec: dict, key: str, kind, where: str):
    """rec[key], checked to exist and to be of type ``kind`` (file_error otherwise)."""
    if key not in rec:
        file_error(path, f"{where}: missing field {key!r}")
    if not isinstance(rec[key], kind):
        file_error(path, f"{where}: field {key!r} must be {getattr(kind, '__name__', kind)}")
    return rec[key]


def read_semantics(path, nodes: dict) -> tuple[list, list]:
    """Validated rooms and objects of an annotation file (see the module docstring).

    Returns:
      rooms: [(id, type index, (min xyz, max xyz) habitat frame)];
      objects: [(id, category index, face start, face stop, room id or None)].
    """
    path = Path(path)
    if not path.is_file():
        file_error(path, "semantics file not found")
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        file_error(path, f"not JSON ({e})")
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        file_error(path, f"field 'format' must be {FORMAT!r}")
    rooms = []
    for k, r in enumerate(doc.get("rooms", [])):
        where = f"rooms[{k}]"
        rtype = require_field(path, r, "type", str, where)
        if rtype not in ROOM_TYPES:
            file_error(path, f"{where}: unknown room type {rtype!r}; expected one of {ROOM_TYPES}")
        box = [np.asarray(require_field(path, r, key, list, where), np.float64)
               for key in ("min", "max")]
        if any(b.shape != (3,) for b in box):
            file_error(path, f"{where}: 'min' and 'max' must be [x, y, z]")
        rooms.append((require_field(path, r, "id", int, where), ROOM_TYPES.index(rtype), box))
    room_ids = {r[0] for r in rooms}
    objects, owner, seen = [], {}, set()
    for k, o in enumerate(require_field(path, doc, "objects", list, "top level")):
        where = f"objects[{k}]"
        oid = require_field(path, o, "id", int, where)
        if oid in seen:
            file_error(path, f"{where}: duplicate object id {oid}")
        seen.add(oid)
        cat = require_field(path, o, "category", str, where)
        if cat not in CATEGORIES:
            file_error(path, f"{where}: unknown category {cat!r}; expected one of {CATEGORIES} "
                        "(leave other objects unannotated: they become structure)")
        node = require_field(path, o, "node", str, where)
        if node not in nodes:
            file_error(path, f"{where}: node {node!r} is not in the mesh")
        first, count = nodes[node]
        lo, hi = o.get("faces", [0, count])
        if not (isinstance(lo, int) and isinstance(hi, int) and 0 <= lo < hi <= count):
            file_error(path, f"{where}: 'faces' {[lo, hi]} is not a range inside node {node!r} "
                        f"(0..{count})")
        for f in range(first + lo, first + hi):
            if f in owner:
                file_error(path, f"{where}: faces overlap those of object id {owner[f]}")
            owner[f] = oid
        room = o.get("room")
        if room is not None and room not in room_ids:
            file_error(path, f"{where}: room {room!r} is not in 'rooms'")
        objects.append((oid, CATEGORIES.index(cat), first + lo, first + hi, room))
    return rooms, objects


def _check_capacity(path, what: str, n: int, cap: int, field: str):
    if n > cap:
        file_error(path, f"{n} {what} exceed SceneSpec.{field} = {cap}")


def _room_tables(rooms, bounds, spec: SceneSpec, path):
    """room_rect (R, 4), room_type (R,), room_valid (R,) and {annotation room id: slot}."""
    if not rooms:
        rooms = [(0, ROOM_TYPES.index(DEFAULT_ROOM_TYPE), None)]
    _check_capacity(path, "rooms", len(rooms), spec.max_rooms, "max_rooms")
    rect = np.zeros((spec.max_rooms, 4), np.float32)
    rtype = np.zeros(spec.max_rooms, np.int32)
    for k, (_, t, box) in enumerate(rooms):
        if box is None:
            rect[k] = bounds
        else:
            corners = habitat_to_mujoco(np.stack(box))
            rect[k] = [*corners[:, :2].min(0), *corners[:, :2].max(0)]
        rtype[k] = t
    valid = np.arange(spec.max_rooms) < len(rooms)
    return rect, rtype, valid, {r[0]: k for k, r in enumerate(rooms)}


def _object_tables(objects, tris, rect, room_slot, spec: SceneSpec, path):
    """obj_category, obj_room, obj_aabb, obj_valid (House fields) and per-face instance ids."""
    _check_capacity(path, "objects", len(objects), spec.max_objects, "max_objects")
    o_cap = spec.max_objects
    cat, room = np.zeros(o_cap, np.int32), np.zeros(o_cap, np.int32)
    aabb = np.zeros((o_cap, 6), np.float32)
    inst = np.zeros(len(tris), np.int32)
    n_rooms = len(room_slot)
    for k, (_, c, lo, hi, rid) in enumerate(objects):
        v = tris[lo:hi].reshape(-1, 3)
        aabb[k] = [*v.min(0), *v.max(0)]
        cat[k], inst[lo:hi] = c, k + 1
        if rid is None:
            centre = 0.5 * (aabb[k, :2] + aabb[k, 3:5])
            inside = np.all((rect[:n_rooms, :2] <= centre) & (centre <= rect[:n_rooms, 2:]), 1)
            room[k] = int(np.argmax(inside)) if inside.any() else 0
        else:
            room[k] = room_slot[rid]
    return cat, room, aabb, np.arange(o_cap) < len(objects), inst


def floor_cells(tris, origin, cell: float, shape) -> np.ndarray:
    """(Hc, Wc) bool cells over floor: a level face (its unit normal's z at least
    ``FLOOR_NORMAL`` either way: a scan's winding need not face up) within ``FLOOR_BAND`` of
    z = 0. tris: (T, 3, 3) simulator frame, floor at z = 0."""
    tris = np.asarray(tris, np.float64)
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    up = np.abs(n[:, 2]) >= FLOOR_NORMAL * np.maximum(np.linalg.norm(n, axis=1), 1e-12)
    near = (tris[..., 2].min(1) <= FLOOR_BAND) & (tris[..., 2].max(1) >= -FLOOR_BAND)
    return occupancy.rasterize(tris[up & near], origin, cell, shape, -FLOOR_BAND, FLOOR_BAND)


def _collision_boxes(tris, bounds, spec: SceneSpec, path):
    """Occupancy grid (obstacles and cells without floor) and the box slot arrays (pos, half,
    valid) of the merged rectangles."""
    shape = tuple(int(np.ceil((bounds[k + 2] - bounds[k]) / spec.cell - 1e-6)) for k in (1, 0))
    grid = occupancy.rasterize(tris, bounds[:2], spec.cell, shape, spec.z_lo, spec.z_hi)
    grid |= ~floor_cells(tris, bounds[:2], spec.cell, shape)
    rects = occupancy.merge_rectangles(grid)
    if spec.max_boxes is None:
        spec = dataclasses.replace(spec, max_boxes=max(1, len(rects)))
    _check_capacity(path, "collision boxes", len(rects), spec.max_boxes, "max_boxes")
    pos, half = occupancy.rectangles_to_boxes(rects, bounds[:2], spec.cell, spec.z_lo, spec.z_hi)
    empty = empty_house(spec.house_spec)
    box_pos, box_half = empty["box_pos"], empty["box_half"]  # unused slots parked below
    box_pos[:len(rects)], box_half[:len(rects)] = pos, half
    return grid, box_pos, box_half, np.arange(spec.max_boxes) < len(rects)


def load_mesh_scene(mesh_path, semantics_path, spec: SceneSpec = SceneSpec()) -> MeshScene:
    """Reads a mesh scene and its annotation into fixed-capacity arrays (module docstring).

    Raises:
      ValueError naming the file and the field: missing file, unknown format, no faces, an
      annotation naming an absent node or a bad field, or more triangles / objects / rooms /
      collision boxes than ``spec`` holds.
    """
    tris_h, rgb, nodes = read_mesh(mesh_path)
    rooms, objects = read_semantics(semantics_path, nodes)
    return scene_of(habitat_to_mujoco(tris_h), rgb, rooms, objects, nodes, spec, mesh_path,
                    semantics_path)


def scene_of(tris, rgb, rooms, objects, nodes, spec: SceneSpec, mesh_path,
             semantics_path, textures: tuple | None = None) -> MeshScene:
    """The MeshScene of triangles ``tris`` (T, 3, 3) in the simulator's frame before the floor
    shift, their colours ``rgb`` (T, 3) and ``read_semantics``' rooms and objects (each
    object's faces one range of ``tris``); ``mesh_path`` and ``semantics_path`` name the files
    in errors. ``textures``: (uv (T, 3, 2), tex (T,), images) of the triangles, or None."""
    if spec.max_triangles is not None:
        _check_capacity(mesh_path, "triangles", len(tris), spec.max_triangles, "max_triangles")
    if spec.max_objects is None:
        spec = dataclasses.replace(spec, max_objects=max(1, len(objects)))
    tris = np.array(tris, np.float64)
    tris[..., 2] -= spec.floor_height
    v = tris.reshape(-1, 3)
    bounds = np.array([*v[:, :2].min(0), *v[:, :2].max(0)], np.float32)
    rect, rtype, rvalid, room_slot = _room_tables(rooms, bounds, spec, semantics_path)
    cat, room, aabb, ovalid, inst = _object_tables(objects, tris, rect, room_slot, spec,
                                                   semantics_path)
    grid, box_pos, box_half, bvalid = _collision_boxes(tris, bounds, spec, mesh_path)
    spec = dataclasses.replace(spec, max_boxes=len(bvalid))
    fields = empty_house(spec.house_spec)  # every House field, also ones added later
    fields.update(box_pos=box_pos, box_half=box_half, box_valid=bvalid, room_rect=rect,
                  room_type=rtype, room_valid=rvalid, obj_category=cat, obj_room=room,
                  obj_aabb=aabb, obj_valid=ovalid, bounds=bounds)
    fields["box_rgba"][:] = (0.5, 0.5, 0.5, 1.0)  # collision proxies, drawn only in top views
    house = House(**fields)
    n = len(tris)
    t = n if spec.max_triangles is None else spec.max_triangles
    mesh = TriMesh(tri=np.zeros((t, 3, 3), np.float32), inst=np.zeros(t, np.int32),
                   rgb=np.zeros((t, 3), np.float32), valid=np.arange(t) < n)
    mesh.tri[:n], mesh.inst[:n], mesh.rgb[:n] = tris, inst, rgb
    if textures is not None:
        uv, tex, images = textures
        slots_uv, slots_tex = np.zeros((t, 3, 2), np.float32), np.full(t, -1, np.int32)
        slots_uv[:n], slots_tex[:n] = uv, tex
        textures = (slots_uv, slots_tex, list(images))
    return MeshScene(mesh=mesh, house=house, occupancy=grid,
                     object_ids=tuple(o[0] for o in objects), nodes=nodes, spec=spec,
                     textures=textures)


def trimmed(scene: MeshScene) -> MeshScene:
    """The scene with as many triangle and box slots as it uses (valid slots come first): a run
    on one scene then renders and collides only what is there (rendering cost grows with T)."""
    t, g = int(scene.mesh.valid.sum()), int(scene.house.box_valid.sum())
    mesh = TriMesh(**{f: getattr(scene.mesh, f)[:t] for f in ("tri", "inst", "rgb", "valid")})
    house = scene.house.replace(**{f.name: getattr(scene.house, f.name)[:g]
                                   for f in dataclasses.fields(scene.house)
                                   if f.name.startswith("box_")})
    spec = dataclasses.replace(scene.spec, max_triangles=t, max_boxes=g)
    textures = scene.textures and (scene.textures[0][:t], scene.textures[1][:t],
                                   scene.textures[2])
    return dataclasses.replace(scene, mesh=mesh, house=house, spec=spec, textures=textures)


def navgrid_config(scene: MeshScene, resolution: float = 0.1) -> NavGridConfig:
    """A NavGridConfig whose fixed shape covers the scene's footprint (origin house.bounds[:2])."""
    b = scene.house.bounds
    shape = tuple(int(np.ceil((b[k + 2] - b[k]) / resolution - 1e-6)) for k in (1, 0))
    return NavGridConfig(resolution=resolution, shape=shape, agent_height=scene.spec.z_hi)


def scene_to_mjcf(scene: MeshScene, camera_hfov_deg: float = 79.0, width: int = 640,
                  height: int = 480) -> str:
    """MJCF of a mesh scene that plain MuJoCo loads: one visual mesh geom per instance
    (``m{inst}``, contype 0, its mean colour), the collision boxes as geoms ``g{i}`` (alpha 0:
    rays and renderers skip them, collisions use them) and the agent of ``sims.mjcf`` last."""
    mesh, house = scene.mesh, scene.house
    assets, geoms = [], []
    for inst in np.unique(mesh.inst[mesh.valid]):
        sel = mesh.valid & (mesh.inst == inst)
        tris = mesh.tri[sel].reshape(-1, 3)
        faces = np.arange(len(tris)).reshape(-1, 3)
        rgb = mesh.rgb[sel].mean(0)
        # shell inertia: open surfaces (a single wall plane) have no volume
        assets.append(f'    <mesh name="mesh{inst}" inertia="shell" vertex="{fmt(tris.ravel())}" '
                      f'face="{" ".join(str(int(f)) for f in faces.ravel())}"/>')
        geoms.append(f'    <geom name="m{inst}" type="mesh" mesh="mesh{inst}" '
                     f'rgba="{fmt(rgb)} 1" contype="0" conaffinity="0" group="1"/>')
    hidden = np.zeros_like(house.box_rgba)  # collision proxies: never seen
    b = house.bounds
    centre = fmt([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2])
    return "\n".join([
        '<mujoco model="ofjax_mesh_scene">',
        '  <compiler angle="radian"/>',
        '  <option gravity="0 0 0"/>',
        f'  <visual><global offwidth="{width}" offheight="{height}"/></visual>',
        '  <asset>',
        '    <material name="agent" rgba="0.9 0.5 0.1 1"/>',
        *assets,
        '  </asset>',
        '  <worldbody>',
        f'    <light name="sun" directional="true" pos="{centre} 10" dir="0.2 0.3 -1"/>',
        *geoms,
        *box_geoms(house.box_pos, house.box_half, hidden, house.box_valid),
        *agent_body(camera_hfov_deg, width, height),
        '  </worldbody>',
        '</mujoco>',
    ])


def _box_triangles(pos, half) -> np.ndarray:
    """(12, 3, 3) triangles of an axis-aligned box, counter-clockwise seen from outside."""
    import trimesh

    box = trimesh.creation.box(extents=2.0 * np.asarray(half, np.float64))
    return (np.asarray(box.vertices) + np.asarray(pos, np.float64))[np.asarray(box.faces)]


def _house_parts(house: House) -> list:
    """[(node name, triangles (n, 3, 3) MuJoCo frame, colours (n, 4) uint8, instance id)] of a
    house's valid boxes, sorted by name: structure boxes one node each, objects one node each."""
    parts = {}  # ("s", slot) or ("o", instance) -> [name, triangles, colours, instance]
    for i in np.flatnonzero(house.box_valid):
        inst = int(house.box_inst[i])
        key = ("s", i) if inst == 0 else ("o", inst)
        if key not in parts:
            name = (f"{i:04d}_structure" if inst == 0 else
                    f"{i:04d}_{CATEGORIES[int(house.obj_category[inst - 1])]}_{inst}")
            parts[key] = [name, [], [], inst]
        parts[key][1].append(_box_triangles(house.box_pos[i], house.box_half[i]))
        parts[key][2].append(np.tile(np.round(np.asarray(house.box_rgba[i]) * 255), (12, 1)))
    return sorted((name, np.concatenate(t), np.concatenate(c).astype(np.uint8), inst)
                  for name, t, c, inst in parts.values())


def house_semantics(house: House, parts: list, one_node: bool) -> dict:
    """The annotation document of a house written as ``parts`` (``_house_parts``)."""
    height = float(np.max(house.box_pos[:, 2] + house.box_half[:, 2]))
    rooms = []
    for r in np.flatnonzero(house.room_valid):
        x0, y0, x1, y1 = (float(v) for v in house.room_rect[r])
        corners = mujoco_to_habitat([[x0, y0, 0.0], [x1, y1, height]])
        rooms.append(dict(id=int(r), type=ROOM_TYPES[int(house.room_type[r])],
                          min=corners.min(0).tolist(), max=corners.max(0).tolist()))
    objects, start = [], 0
    for name, tri, _, inst in parts:
        if inst > 0:
            rec = dict(id=inst, category=CATEGORIES[int(house.obj_category[inst - 1])],
                       node="house" if one_node else name, room=int(house.obj_room[inst - 1]))
            if one_node:
                rec["faces"] = [start, start + len(tri)]
            objects.append(rec)
        start += len(tri)
    objects.sort(key=lambda o: o["id"])  # object k of the file is instance k + 1 again
    return dict(format=FORMAT, rooms=rooms, objects=objects)


def write_house_mesh(house: House, out_dir, fmt: str = "glb", one_node: bool = False) -> dict:
    """A procedural house as a mesh scene file plus its annotation (the project's test scenes).

    Every valid box becomes 12 triangles in habitat's frame; structure boxes are nodes
    ``{slot:04d}_structure``, each object one node ``{first slot:04d}_{category}_{instance}``
    holding all its boxes, so sorted node order is slot order and loading gives back the box
    renderer's instance ids. With ``one_node`` everything is one node ``house`` and objects are
    annotated by face ranges (as single-mesh scans are).

    Args:
      house: one House (NumPy); its valid objects must be slots 0..n-1, each with boxes.
      out_dir: folder (created).  fmt: "glb" or "obj".
    Returns:
      dict of the written paths: mesh, semantics.
    """
    import trimesh

    parts = _house_parts(house)
    insts = sorted(p[3] for p in parts if p[3] > 0)
    if insts != list(range(1, int(np.sum(house.obj_valid)) + 1)):
        raise ValueError("write_house_mesh needs objects in slots 0..n-1, each with boxes")
    nodes = [("house", np.concatenate([p[1] for p in parts]),
              np.concatenate([p[2] for p in parts]), 0)] if one_node else parts
    scene = trimesh.Scene()
    for name, tri, col, _ in nodes:
        v = mujoco_to_habitat(tri.reshape(-1, 3))
        m = trimesh.Trimesh(vertices=v, faces=np.arange(len(v)).reshape(-1, 3), process=False)
        m.visual.face_colors = col
        scene.add_geometry(m, node_name=name, geom_name=name)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = dict(mesh=out / f"scene.{fmt}", semantics=out / "semantics.json")
    scene.export(str(paths["mesh"]))
    paths["semantics"].write_text(json.dumps(house_semantics(house, parts, one_node), indent=1))
    return paths

