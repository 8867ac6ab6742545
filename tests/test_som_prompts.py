"""Set-of-marks drawing (placement in regions, no overlaps, batches, history frames) and the
prompt sets (verbatim paper prompts, history add-on, validation of the data files)."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from ofjax import prompts, som
from ofjax.answers import parse_frontier, parse_presence

# The paper's appendix prompts, copied here independently of the data files.
PAPER_FRONTIER = """\
Assume the labeled frontiers A, B, C represent possible places to go.
Each frontier is a detected boundary between explored and unexplored space.

Estimate the probability that each frontier leads to (or is already around) a
plant when moving towards it and continuing exploration.
Unseen labels should have a probability of 0.5.

Consider long-term navigation potential, not only immediate visibility.
Some frontiers may lead to larger unexplored regions.
Use the local neighborhood context around each frontier.

Return only a JSON list with one dictionary.
Each key is a frontier label; each value is a list:
(1) a probability in [0,1], and
(2) a short explanation.

Format:
{"A": [0.3, "reason"], "B": [0.2, "reason"], ...}"""

PAPER_PRESENCE = """\
Based on this image, estimate the probability that a
toilet is in the camera field of view,
within five meters, and reachable.

If the object is reflected in a mirror, behind glass,
barely visible, heavily occluded, or unreachable,
it should be considered absent.

Probabilities should be close to 0 (absent) or 1 (present).
Add one sentence of reasoning.

Return a JSON list with one dictionary.

Format:
{"probability": 0.9, "reason": "reason"}"""

PAPER_HISTORY = ("Consider the history of images of already visited places, and adjust the "
                 "probabilities accordingly, reducing probabilities for frontiers that lead into "
                 "already visited areas or look similar to already visited places.")


def _scene(h=120, w=160):
    rng = np.random.default_rng(0)
    return rng.integers(60, 200, (h, w, 3), dtype=np.uint8)


def _min_gap(centres) -> float:
    d = np.hypot(*(centres[:, None] - centres[None]).transpose(2, 0, 1).astype(float))
    np.fill_diagonal(d, np.inf)
    return d.min()


# --- Set-of-marks ----------------------------------------------------------------------------

def test_marks_drawn_at_valid_centres_only():
    rgb = _scene()
    pix = np.array([[40, 30], [0, 0], [120, 90], [80, 60]], np.float32)
    valid = np.array([True, False, True, False])
    image, labels = som.draw_marks(rgb, pix, valid)
    assert labels == ["A", "B"]
    assert image.shape == rgb.shape and image.dtype == np.uint8
    assert np.array_equal(rgb, _scene())  # input untouched
    changed = np.any(image != rgb, axis=-1)
    r = som.mark_radius(rgb.shape[:2])
    for u, v in pix[valid].astype(int):
        patch = changed[v - r:v + r + 1, u - r:u + r + 1]
        assert patch.mean() > 0.5
        # White disc behind a dark letter: both extremes appear inside the mark.
        vals = image[v - r:v + r + 1, u - r:u + r + 1].reshape(-1, 3)
        assert (vals.min(axis=1) == 255).mean() > 0.15 and (vals.max(axis=1) < 60).any()
    # The invalid slots (a corner and the centre) are not drawn.
    assert not changed[60, 80] and not changed[:5, :5].any()
    # Nothing far from the marks changes.
    far = np.ones_like(changed)
    for u, v in pix[valid].astype(int):
        far[max(0, v - r - 4):v + r + 5, max(0, u - r - 4):u + r + 5] = False
    assert not changed[far].any()


def test_marks_stay_inside_the_image_and_apart():
    rgb = np.full((48, 64, 3), 128, np.uint8)
    pix = np.array([[0, 0], [63, 47], [-10, 20]], np.float32)
    image, labels = som.draw_marks(rgb, pix, np.ones(3, bool))
    assert labels == ["A", "B", "C"]
    r = som.mark_radius(rgb.shape[:2])
    margin = som.mark_margin(rgb.shape[:2])
    centres = som.mark_centres(pix, np.ones(3, bool), rgb.shape[:2])
    assert (centres >= margin).all()
    assert (centres[:, 0] <= 63 - margin).all() and (centres[:, 1] <= 47 - margin).all()
    # The image is barely larger than three discs: the rings may touch, the discs do not.
    assert _min_gap(centres) >= 2 * r
    changed = np.any(image != 128, axis=-1)
    assert not changed[0].any() and not changed[-1].any()  # discs do not touch the border
    for x, y in centres:
        assert changed[y, x - r // 2:x + r // 2].any()


def test_crowded_marks_are_nudged_apart():
    # Eleven clusters (the paper's K) within a few pixels of each other, plus coincident ones.
    rng = np.random.default_rng(3)
    pix = np.concatenate([rng.normal([80, 60], 3, (9, 2)), [[40, 40], [40, 40]]])
    valid = np.ones(11, bool)
    centres = som.mark_centres(pix, valid, (120, 160))
    margin = som.mark_margin((120, 160))
    assert _min_gap(centres) >= 2 * margin
    assert (centres >= margin).all() and (centres[:, 0] <= 159 - margin).all()
    assert (centres[:, 1] <= 119 - margin).all()
    # Far-apart marks are not moved at all.
    lone = np.array([[30, 30], [130, 90]], np.float32)
    np.testing.assert_array_equal(som.mark_centres(lone, np.ones(2, bool), (120, 160)), lone)


def _clearance_reference(mask) -> np.ndarray:
    """Exact distance of each pixel of ``mask`` to the nearest pixel outside it (the image
    border counts as outside)."""
    padded = np.pad(mask, 1).astype(np.uint8)
    return cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]


def test_region_marks_sit_at_the_deepest_point_of_their_region():
    h, w = 120, 160
    regions = np.full((h, w), -1, np.int32)
    regions[20:100, 10:40] = 0  # an L shape: its mean pixel lies outside it
    regions[70:100, 40:150] = 0
    regions[10:50, 90:150] = 2  # a block whose cluster centre is on its edge
    regions[55:60, 60:80] = 1  # an invalid slot's region
    pix = np.array([[60, 60], [70, 57], [90, 10]], np.float32)
    valid = np.array([True, False, True])
    centres = som.mark_centres(pix, valid, (h, w), regions)
    for (x, y), slot in zip(centres, [0, 2]):
        assert regions[y, x] == slot
        depth = _clearance_reference(regions == slot)
        assert depth[y, x] >= depth.max() - 1.5  # deepest up to the approximation
    # Drawn: the discs cover their own region, not the space around it.
    rgb = _scene()
    image, labels = som.draw_marks(rgb, pix, valid, regions)
    assert labels == ["A", "B"]
    changed = np.any(image != rgb, axis=-1)
    assert (regions[changed] >= 0).mean() > 0.9
    # A region attached to no valid slot draws nothing.
    assert not changed[regions == 1].any()


def test_thin_region_mark_stays_near_the_cluster_centre():
    regions = np.full((120, 160), -1, np.int32)
    regions[59:62, 20:141] = 0  # a 3-px band: every pixel of its middle row is equally deep
    centres = som.mark_centres(np.array([[33.2, 70.0]]), np.ones(1, bool), (120, 160), regions)
    np.testing.assert_array_equal(centres, [[33, 60]])


def test_region_at_the_image_border_keeps_the_disc_inside():
    regions = np.full((120, 160), -1, np.int32)
    regions[:30, :30] = 0  # reaches the corner; only part of it can hold a disc
    regions[:4, 60:100] = 1  # too thin near the top edge to hold one at all
    pix = np.array([[1, 1], [80, 0]], np.float32)
    centres = som.mark_centres(pix, np.ones(2, bool), (120, 160), regions)
    margin = som.mark_margin((120, 160))
    assert (centres >= margin).all()
    x, y = centres[0]
    assert regions[y, x] == 0
    assert centres[1][0] == 80 and centres[1][1] == margin  # clamped below the band


def test_empty_region_falls_back_to_the_centre_pixel():
    regions = np.full((120, 160), -1, np.int32)
    regions[10:40, 10:40] = 1
    pix = np.array([[100, 80], [25, 25]], np.float32)
    centres = som.mark_centres(pix, np.ones(2, bool), (120, 160), regions)
    np.testing.assert_array_equal(centres[0], [100, 80])


@pytest.mark.parametrize("regions, match", [
    (np.zeros((120, 159), np.int32), "integer image"),
    (np.zeros((120, 160), np.float32), "integer image"),
    (np.full((120, 160), 2, np.int32), r"\[-1, 2\)"),
    (np.full((120, 160), -2, np.int32), r"\[-1, 2\)"),
])
def test_bad_regions_are_rejected(regions, match):
    with pytest.raises(ValueError, match=match):
        som.draw_marks(_scene(), np.zeros((2, 2)), np.ones(2, bool), regions)


def test_bad_images_are_rejected():
    with pytest.raises(ValueError, match="uint8"):
        som.draw_marks(np.zeros((120, 160, 3), np.float32), np.zeros((1, 2)), np.ones(1, bool))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        som.draw_marks(np.zeros((120, 160), np.uint8), np.zeros((1, 2)), np.ones(1, bool))
    with pytest.raises(ValueError, match="pix"):
        som.draw_marks(_scene(), np.zeros((3, 2)), np.ones(2, bool))


def test_batch_matches_single_frames():
    rng = np.random.default_rng(1)
    b, k, h, w = 4, 5, 120, 160
    rgb = rng.integers(0, 255, (b, h, w, 3), dtype=np.uint8)
    pix = rng.uniform(0, [w, h], (b, k, 2)).astype(np.float32)
    valid = rng.random((b, k)) < 0.7
    regions = rng.integers(-1, k, (b, h // 8, w // 8)).repeat(8, 1).repeat(8, 2)
    for reg in (None, regions):
        images, labels = som.draw_marks_batch(rgb, pix, valid, reg)
        assert images.shape == rgb.shape
        for i in range(b):
            one, one_labels = som.draw_marks(rgb[i], pix[i], valid[i],
                                             None if reg is None else reg[i])
            np.testing.assert_array_equal(images[i], one)
            assert labels[i] == one_labels
    assert not np.array_equal(images, rgb)
    with pytest.raises(ValueError, match="batch size"):
        som.draw_marks_batch(rgb, pix[:3], valid)
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        som.draw_marks_batch(rgb[0], pix[0], valid[0])


def test_labels_follow_slot_order_and_letter_limit():
    assert som.mark_labels(np.array([False, True, True, False, True])) == ["A", "B", "C"]
    assert som.mark_labels(np.zeros(11, bool)) == []
    with pytest.raises(ValueError):
        som.mark_labels(np.ones(27, bool))


def test_history_frames_are_downscaled_and_tagged_newest_last():
    frames = [np.full((240, 320, 3), 128, np.uint8)] * 3
    out = som.history_frames(frames, scale=0.5)
    assert [f.shape for f in out] == [(120, 160, 3)] * 3
    assert np.array_equal(frames[0], np.full((240, 320, 3), 128, np.uint8))  # untouched
    for f in out:
        tag = np.any(f != 128, axis=-1)
        assert tag[:5, :5].all() and not tag[40:, 60:].any()  # a box at the top-left only
        assert (f[tag].max(axis=1) < 60).any()  # dark text on it
    # "t-3", "t-2", "t-1": the tags differ, the images elsewhere do not.
    assert not np.array_equal(out[0], out[1]) and not np.array_equal(out[1], out[2])
    assert som.history_frames([]) == []
    with pytest.raises(ValueError, match="scale"):
        som.history_frames(frames, scale=0.0)


def test_encode_jpeg_round_trip():
    rgb = _scene()
    rgb[:, :40] = (255, 0, 0)  # red stays red: channels are swapped for OpenCV and back
    data = som.encode_jpeg(rgb)
    assert data[:2] == b"\xff\xd8"
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR),
                        cv2.COLOR_BGR2RGB)
    assert back.shape == rgb.shape
    assert back[60, 10, 0] > 200 and back[60, 10, 2] < 60


# --- Prompt sets -----------------------------------------------------------------------------

def test_default_prompts_are_the_papers_verbatim():
    assert prompts.DEFAULT_PROMPTS.id == "paper@v1"
    assert prompts.frontier_prompt(["A", "B", "C"], "plant") == PAPER_FRONTIER
    assert prompts.presence_prompt("toilet") == PAPER_PRESENCE
    with pytest.raises(dataclasses.FrozenInstanceError):
        prompts.DEFAULT_PROMPTS.frontier = "x"


def test_history_add_on():
    hist = prompts.load_prompt_set("paper_history")
    assert hist.id == "paper_history@v1"
    # Without history images it is the paper's prompt; with them it adds the paper's add-on
    # before the answer-format instructions.
    assert prompts.frontier_prompt(["A", "B", "C"], "plant", hist) == PAPER_FRONTIER
    text = prompts.frontier_prompt(["A", "B", "C"], "plant", hist, history=3)
    assert PAPER_HISTORY in text
    assert text.index(PAPER_HISTORY) < text.index("Return only a JSON list")
    assert text.replace(hist.history + "\n\n", "") == PAPER_FRONTIER
    assert prompts.presence_prompt("toilet", hist) == PAPER_PRESENCE
    with pytest.raises(ValueError, match="no history add-on"):
        prompts.frontier_prompt(["A"], "plant", history=1)
    with pytest.raises(ValueError, match="labels"):
        prompts.frontier_prompt([], "plant")


def test_shipped_prompt_sets_load_and_their_examples_parse():
    names = prompts.available_prompt_sets()
    assert set(names) >= {"paper", "paper_history", "no_reasons", "numeric_only", "rephrased"}
    texts = set()
    for name in names:
        ps = prompts.load_prompt_set(name)
        assert ps.name == name and ps.id == f"{name}@v{ps.version}" and ps.description
        frontier = prompts.frontier_prompt(["A", "B"], "sofa", ps)
        presence = prompts.presence_prompt("sofa", ps)
        assert "A, B" in frontier and "sofa" in frontier and "sofa" in presence
        texts.add((frontier, presence))
        # The answer format each prompt shows is one the parser reads.
        example = frontier.split("Format:")[-1].split("for example:")[-1]
        assert parse_frontier(example, ["A", "B"]).ok, name
        assert parse_presence(presence.split("Format:")[-1].split("example:")[-1]).ok, name
    assert len(texts) == len(names) - 1  # only paper_history equals paper (without history)


def _valid_set(**changes) -> dict:
    data = {"name": "mine", "version": 2, "description": "d",
            "frontier": ["{labels}", "{target_object}"], "presence": "is {target_object}?"}
    return {**data, **changes}


@pytest.mark.parametrize("changes, match", [
    ({"frontier": "{labels} {target} {x}"}, r"unknown placeholder\(s\) \{target\}, \{x\}"),
    ({"frontier": "{labels} only"}, r"lacks \{target_object\}"),
    ({"presence": "{labels} {target_object}"}, r"unknown placeholder\(s\) \{labels\}"),
    ({"presence": "no placeholder"}, r"lacks \{target_object\}"),
    ({"frontier": "{labels} {target_object} {"}, "doubled"),
    ({"frontier": "{labels} {target_object} {}"}, r"unknown placeholder\(s\) \{\}"),
    ({"history": "see history"}, r"no \{history\}"),
    ({"history": "{target_object}", "frontier": "{labels}{target_object}{history}"},
     "unknown placeholder"),
    ({"version": 0}, "version"),
    ({"version": "1"}, "version"),
    ({"name": "Bad Name"}, "name"),
    ({"extra": 1}, "unknown keys"),
    ({"frontier": 3}, "string"),
])
def test_bad_prompt_sets_are_rejected(changes, match):
    with pytest.raises(ValueError, match=match):
        prompts.prompt_set_from_dict(_valid_set(**changes))


def test_custom_prompt_set():
    ps = prompts.prompt_set_from_dict(_valid_set())
    assert ps.id == "mine@v2"
    assert prompts.frontier_prompt(["A", "B"], "bed", ps) == "A, B\nbed"
    assert prompts.presence_prompt("bed", ps) == "is bed?"
    with pytest.raises(ValueError, match="missing keys"):
        prompts.prompt_set_from_dict({"name": "x", "version": 1, "frontier": "{labels}"})
    with pytest.raises(ValueError, match="unknown prompt set"):
        prompts.load_prompt_set("../paper")

