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
from pathlib import Path

import numpy as np

from sims.export import habitat_to_mujoco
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
