"""experiments.bench.bench_mesh: triangles split to a scan's size keep the surface; a tiny
`ofjax bench mesh` prints a row per renderer and batch size."""
import numpy as np

from experiments import cli
from sims.scan import split_triangles


def _area(tri):
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)


def test_split_triangles_bounds_the_edges_and_keeps_the_surface():
    rng = np.random.default_rng(0)
    tri = rng.uniform(-2, 2, (20, 3, 3))
    small, src = split_triangles(tri, 0.3)
    edges = np.linalg.norm(small - np.roll(small, 1, axis=1), axis=-1)
    assert edges.max() <= 0.3 + 1e-6 and len(small) > 20
    np.testing.assert_allclose(np.bincount(src, _area(small.astype(np.float64)), 20), _area(tri),
                               rtol=1e-5)


def test_bench_mesh_prints_a_row_per_path_and_size(capsys):
    assert cli.main(["bench", "mesh", "--batch-sizes", "1,2", "--resolution", "24x16",
                     "--repeats", "1", "--max-edge", "1.0"]) in (0, None)
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| bvh") or
            line.startswith("| brute") or line.startswith("| box")]
    assert len(rows) == 6, out
    assert cli.main(["bench", "mesh", "--paths", "nope"]) == 2
    assert "bad --paths" in capsys.readouterr().err
