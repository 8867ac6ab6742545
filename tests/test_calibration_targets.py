"""experiments.studies.calibration_targets on hand-written calibration folders (no simulation): each
target's figure against stats on the rows, its verdict, and the claims' paired differences."""
from __future__ import annotations

import gzip
import json

import numpy as np
import pytest

from experiments.studies import calibration_targets as ct
from experiments.studies import stats
RNG = np.random.default_rng(3)
EPISODES = 60
SR = dict(random_actions=0.0, gt_path=1.0, nearest_frontier=0.5, exploration_only=0.55,
          openfrontier=0.8, oracle_vlm=0.95, random_frontier=0.5, gt_semantics=0.9)


def rows_for(method: str, sr: float, point=None) -> list[dict]:
    won = RNG.random(EPISODES) < sr
    modes = ("false_positive", "max_steps", "false_positive", "stuck")
    return [dict(episode_id=str(i), scene_id=f"house_{i % 6}", method=method,
                 success=int(w), spl=0.5 * w, soft_spl=0.5, distance_to_goal=0.0 if w else 2.0,
                 object_category="chair", vlm="semantic",
                 failure_mode="success" if w else modes[i % 4], point=point or {}) for i, w in enumerate(won)]


def write(path, rows, packed=False):
    path.mkdir(parents=True)
    text = "".join(json.dumps(r) + "\n" for r in rows)
    if packed:
        with gzip.open(path / "results.jsonl.gz", "wt") as f:
            f.write(text)
    else:
        (path / "results.jsonl").write_text(text)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("calibration")
    hm3d = [r for m, sr in SR.items() for r in rows_for(m, sr)]
    write(root / "hm3d-like", hm3d, packed=True)
    write(root / "mp3d-like", [r for m in ("openfrontier", "exploration_only")
                               for r in rows_for(m, 0.4)])
    quality = [r for q, sr in ((0.0, 0.5), (0.5, 0.7), (1.0, 0.8))
               for r in rows_for("openfrontier", sr, {ct.QUALITY: q})]
    write(root / "vlm_quality" / "all", quality)
    ct.main([str(root)])
    return root, hm3d, quality


def read_csv(path) -> list[dict]:
    import csv
    with open(path) as f:
        return list(csv.DictReader(f))


def test_sr_targets_are_the_house_clustered_rates(folder):
    root, hm3d, _ = folder
    got = {r["target"]: r for r in read_csv(root / "targets.csv")}
    for method, op, bound in ct.SR_TARGETS:
        rows = [r for r in hm3d if r["method"] == method]
        want = stats.cluster_mean_ci([r["success"] for r in rows], [r["scene_id"] for r in rows])
        cell = got[f"{method} SR"]
        assert float(cell["measured (95% CI over houses)"]) == pytest.approx(want[0])
        assert float(cell["measured (95% CI over houses) low"]) == pytest.approx(want[1])
        assert cell["holds"] == ("true" if (want[0] <= bound if op == "<=" else want[0] >= bound)
                                 else "false")


def test_gap_quality_rise_and_failure_lead(folder):
    root, hm3d, quality = folder
    got = read_csv(root / "targets.csv")
    gap = next(r for r in got if r["target"].startswith("openfrontier - nearest_frontier"))
    a = {r["episode_id"]: r for r in hm3d if r["method"] == "nearest_frontier"}
    b = {r["episode_id"]: r for r in hm3d if r["method"] == "openfrontier"}
    keys = sorted(a)
    d = stats.cluster_paired_difference([a[k]["success"] for k in keys],
                                        [b[k]["success"] for k in keys],
                                        [a[k]["scene_id"] for k in keys])
    assert float(gap["measured (95% CI over houses) low"]) == pytest.approx(d["low"])
    rise = next(r for r in got if r["target"].startswith("SR rise"))
    sr = lambda q: np.mean([r["success"] for r in quality if r["point"][ct.QUALITY] == q])  # noqa: E731
    assert float(rise["measured (95% CI over houses)"]) == pytest.approx(sr(1.0) - sr(0.0))
    assert rise["holds"] == ("true" if sr(1.0) - sr(0.0) >= 0.25 and sr(0.5) >= sr(0.0)
                             and sr(1.0) >= sr(0.5) else "false")
    lead = next(r for r in got if r["target"].startswith("openfrontier's failures"))
    assert lead["holds"] == "false"  # the rows' failures: false_positive, then stuck


def test_claims_per_split(folder):
    root, _, _ = folder
    got = read_csv(root / "claims.csv")
    assert {r["split"] for r in got} == {"hm3d-like", "mp3d-like"}
    fp = [r for r in got if r["figure"].endswith("false_positive share of failures")]
    assert all(0.0 <= float(r["measured (95% CI over houses)"]) <= 1.0 for r in fp)
    assert (root / "claims.md").read_text().startswith("| claim |")


def test_context_claims_and_the_frontier_scores_share(tmp_path):
    """A --context-twins run's rows: each method's gain from the relation, paired by episode,
    and openfrontier's gain minus exploration_only's on the episodes all four runs share."""
    rate = {("openfrontier", "goal"): 0.7, ("openfrontier", "category"): 0.4,
            ("exploration_only", "goal"): 0.6, ("exploration_only", "category"): 0.4}
    rows = []
    for (method, how), sr in rate.items():
        for r in rows_for(method, sr):
            rows.append(dict(r, told=how))
    rows = [r for r in rows if not (r["method"] == "openfrontier" and r["episode_id"] == "0")]
    write(tmp_path / "context", rows)
    table = ct.claims({}, None, ct.load(str(tmp_path / "context")))
    got = {row[2]: row[3] for row in table.rows}
    success = {(r["method"], r["told"], r["episode_id"]): r["success"] for r in rows}
    shared = [str(i) for i in range(1, EPISODES)]
    gain = {m: np.array([success[(m, "goal", e)] - success[(m, "category", e)] for e in shared],
                        float) for m in ("openfrontier", "exploration_only")}
    share = next(v for k, v in got.items() if k.startswith("the frontier scores' share"))
    assert share.value == pytest.approx((gain["openfrontier"] - gain["exploration_only"]).mean())
    assert share.low <= share.value <= share.high
    ex = next(v for k, v in got.items() if k.startswith("exploration_only: SR told"))
    all_ex = np.array([success[("exploration_only", "goal", str(e))]
                       - success[("exploration_only", "category", str(e))]
                       for e in range(EPISODES)], float)
    assert ex.value == pytest.approx(all_ex.mean())
