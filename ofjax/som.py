"""Set-of-marks images: a lettered disc per frontier cluster, drawn with OpenCV on the host.

The VLM is asked about each lettered mark (``ofjax.prompts``). Small open models misread small,
low-contrast or overlapping tags, so every mark is a large filled white disc with a black ring
and a bold black letter, sized from the image, wholly inside the image, and the discs are
nudged apart until they do not overlap (where the image has room for them).

Placement: without regions a disc sits at the cluster's centre pixel (``Frontiers.pix``, a
member pixel of the cluster). With a region image (slot id per pixel, -1 elsewhere: a frontier
segmentation such as FrontierNet's; ``ofjax.frontiers.detect`` returns centres only) it sits at
the region pixel farthest from the region's boundary, where the disc covers as much of its own
region as possible; among equally deep pixels (to 1 px) the one nearest the centre pixel wins,
so thin regions keep their mark near the centre. Only region pixels whose disc fits inside the
image are candidates, when there are any.

History frames for the history-augmented prompt (``history_frames``) are recent keyframes,
downscaled and tagged "t-1" (most recent), "t-2", ..., sent as extra images after the marked one.
"""
from __future__ import annotations

import functools
import string

import cv2
import numpy as np

LETTERS = string.ascii_uppercase
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_WHITE = (255, 255, 255)
_BLACK = (0, 0, 0)
_NUDGE_ITERS = 64  # bound on the separation passes (enough for 26 marks in practice)
_GOLDEN = 2.399963  # rad; spreads the push directions of coincident marks


def mark_radius(image_hw) -> int:
    """Disc radius in pixels for an image of (H, W): 5% of the short side, at least 9 px."""
    return max(9, int(round(0.05 * min(image_hw))))


def _ring(radius: int) -> int:
    """Thickness of the black ring around a disc, px."""
    return max(2, radius // 8)


def mark_margin(image_hw) -> int:
    """Distance from a disc's centre beyond which it changes no pixel, px: the outer edge of
    its ring plus the antialiasing spill (under 1.5 px)."""
    radius = mark_radius(image_hw)
    return radius + _ring(radius) // 2 + 2


def mark_labels(valid) -> list[str]:
    """Letters of the valid slots in slot order: the i-th valid slot gets the i-th letter.

    Args:
      valid: (K,) bool.
    Returns:
      labels, where labels[i] marks slot ``np.flatnonzero(valid)[i]``.
    """
    n = int(np.count_nonzero(valid))
    if n > len(LETTERS):
        raise ValueError(f"{n} marks but only {len(LETTERS)} letters")
    return list(LETTERS[:n])


def _image(rgb, name: str = "rgb", batched: bool = False) -> np.ndarray:
    """rgb as an (H, W, 3) (or, batched, (B, H, W, 3)) uint8 array; ValueError otherwise."""
    rgb = np.asarray(rgb)
    ndim = 4 if batched else 3
    if rgb.ndim != ndim or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        shape = "(B, H, W, 3)" if batched else "(H, W, 3)"
        raise ValueError(f"{name} must be a {shape} uint8 image, got {rgb.dtype} {rgb.shape}")
    return rgb


def _check_regions(regions, image_hw, k: int) -> np.ndarray:
    """regions as an (H, W) int array of slot ids in [-1, K); ValueError otherwise."""
    regions = np.asarray(regions)
    if regions.shape != tuple(image_hw) or not np.issubdtype(regions.dtype, np.integer):
        raise ValueError(f"regions must be an (H, W) = {tuple(image_hw)} integer image of slot "
                         f"ids, got {regions.dtype} {regions.shape}")
    if regions.size and (regions.min() < -1 or regions.max() >= k):
        raise ValueError(f"region ids must lie in [-1, {k}), got [{regions.min()}, "
                         f"{regions.max()}]")
    return regions


def region_clearance(regions) -> np.ndarray:
    """(H, W) float32 distance of each pixel to the nearest pixel outside its own region, px
    (OpenCV's 5x5-mask approximation of Euclidean distance, within a few percent).

    A pixel next to another region, to background (-1) or on the image border has clearance 0;
    background pixels have 0.
    """
    inner = regions >= 0
    inner[1:] &= regions[1:] == regions[:-1]
    inner[:-1] &= regions[:-1] == regions[1:]
    inner[:, 1:] &= regions[:, 1:] == regions[:, :-1]
    inner[:, :-1] &= regions[:, :-1] == regions[:, 1:]
    inner[[0, -1], :] = False
    inner[:, [0, -1]] = False
    return cv2.distanceTransform(inner.view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5)


def _region_anchors(regions, pix, lo, hi) -> np.ndarray:
    """The disc centre each region offers (see the module docstring), for all slots at once.

    Args:
      regions: (H, W) int slot id per pixel, -1 elsewhere.
      pix: (K, 2) [u, v] cluster centre of each slot (the tie-break target).
      lo, hi: (2,) [x, y] corners of the box where a disc fits inside the image.
    Returns:
      (K, 2) float64 [x, y], NaN for slots without region pixels.
    """
    h, w = regions.shape
    k = len(pix)
    # Rank 1: fitting before not fitting, then whole-pixel depth (depth < h + w).
    rank = region_clearance(regions).astype(np.int32)  # floor, as clearance >= 0
    x0, y0 = np.ceil(lo).astype(int)
    x1, y1 = np.floor(hi).astype(int)
    rank[y0:y1 + 1, x0:x1 + 1] += h + w
    idx = np.flatnonzero(regions.ravel() >= 0)
    slot = regions.ravel()[idx].astype(np.intp)
    rank = rank.ravel()[idx]
    best = np.full(k, -1, np.int32)
    np.maximum.at(best, slot, rank)
    top = np.flatnonzero(rank == best[slot])  # few pixels: each region's deepest ridge
    idx, slot = idx[top], slot[top]
    ys, xs = np.divmod(idx, w)
    # Rank 2: nearest the cluster centre; exact ties go to the lowest raster index.
    target = np.rint(np.clip(np.nan_to_num(pix), 0, [w - 1, h - 1])).astype(np.int64)
    d2 = (xs - target[slot, 0]) ** 2 + (ys - target[slot, 1]) ** 2
    key = d2 * regions.size + idx
    nearest = np.full(k, np.iinfo(np.int64).max)
    np.minimum.at(nearest, slot, key)
    found = nearest < np.iinfo(np.int64).max
    out = np.full((k, 2), np.nan)
    out[found] = np.stack(np.divmod(nearest[found] % regions.size, w)[::-1], -1)
    return out


def _separate(centres, gap: float, lo, hi) -> np.ndarray:
    """Centres (n, 2) pushed apart pairwise until no two are closer than ``gap`` (or the pass
    bound is hit), clamped to the box [lo, hi] after every pass."""
    c = centres.copy()
    n = len(c)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    # Coincident marks have no direction between them: use a fixed one per pair, opposite
    # for the two members (the angle is symmetric in i, j; the sign is not).
    angle = _GOLDEN * (i + j + 1)
    fallback = np.stack([np.cos(angle), np.sin(angle)], -1) * np.sign(i - j)[..., None]
    for _ in range(_NUDGE_ITERS):
        d = c[:, None] - c[None]
        dist = np.hypot(d[..., 0], d[..., 1])
        close = (dist < gap) & (i != j)
        if not close.any():
            break
        unit = np.where(dist[..., None] > 1e-9, d / np.maximum(dist, 1e-9)[..., None], fallback)
        # Aim 2 px past the gap: pairs pushed to exactly the gap would re-trigger on rounding
        # and chains would converge only geometrically.
        push = np.where(close, 0.5 * (gap + 2.0 - dist), 0.0)
        c = np.clip(c + (unit * push[..., None]).sum(1), lo, hi)
    return c


def mark_centres(pix, valid, image_hw, regions=None) -> np.ndarray:
    """Integer disc centres of the valid slots, in slot order (see the module docstring).

    Args:
      pix: (K, 2) [u, v] pixel of each slot's cluster centre.
      valid: (K,) bool.
      image_hw: (H, W).
      regions: optional (H, W) int slot id of each pixel, -1 where no cluster.
    Returns:
      (n, 2) int32 [x, y] with n = valid.sum(); every disc lies inside the image and, where the
      image has room, no two overlap.
    """
    pix = np.asarray(pix, np.float64)
    valid = np.asarray(valid, bool)
    if pix.shape != (len(valid), 2):
        raise ValueError(f"pix must be (K, 2) with K = len(valid) = {len(valid)}, "
                         f"got {pix.shape}")
    h, w = image_hw
    margin = mark_margin(image_hw)
    lo = np.array([margin, margin], np.float64)
    hi = np.maximum(lo, [w - 1 - margin, h - 1 - margin])
    slots = np.flatnonzero(valid)
    centres = np.clip(np.nan_to_num(pix[slots]), lo, hi)
    if regions is not None:
        anchors = _region_anchors(_check_regions(regions, image_hw, len(valid)), pix, lo, hi)
        anchors = anchors[slots]
        # A region with no pixel where the disc fits gives an anchor that is clamped, too.
        centres = np.clip(np.where(np.isnan(anchors), centres, anchors), lo, hi)
    # One extra pixel of gap absorbs the rounding to whole pixels.
    centres = _separate(centres, 2.0 * margin + 1.0, lo, hi)
    return np.rint(centres).astype(np.int32)


@functools.cache
def _glyph(letter: str, radius: int):
    """(font scale, stroke thickness, (dx, dy) text origin from the centre) of a letter that
    fills about 65% of a disc's height."""
    thick = max(1, radius // 6)
    (_, th), _ = cv2.getTextSize(letter, _FONT, 1.0, thick)
    scale = 1.3 * radius / max(th, 1)
    (tw, th), _ = cv2.getTextSize(letter, _FONT, scale, thick)
    return scale, thick, (-(tw // 2), th // 2)


def _draw_one(image, letter: str, centre, radius: int) -> None:
    """Draws one disc-and-letter mark in place."""
    cx, cy = int(centre[0]), int(centre[1])
    ring = _ring(radius)
    # A black disc under a smaller white one: the same ring as a thick circle outline, drawn
    # about 10x faster by OpenCV.
    cv2.circle(image, (cx, cy), radius + ring // 2, _BLACK, thickness=-1, lineType=cv2.LINE_AA)
    cv2.circle(image, (cx, cy), radius - (ring + 1) // 2, _WHITE, thickness=-1,
               lineType=cv2.LINE_AA)
    scale, thick, (dx, dy) = _glyph(letter, radius)
    cv2.putText(image, letter, (cx + dx, cy + dy), _FONT, scale, _BLACK, thick, cv2.LINE_AA)


def _draw_into(image, pix, valid, regions) -> list[str]:
    """Draws the marks of one frame into ``image`` (H, W, 3) uint8, in place; their labels."""
    labels = mark_labels(valid)
    radius = mark_radius(image.shape[:2])
    for letter, centre in zip(labels, mark_centres(pix, valid, image.shape[:2], regions)):
        _draw_one(image, letter, centre, radius)
    return labels


def draw_marks(rgb, pix, valid, regions=None):
    """Set-of-marks image of one frame.

    Args:
      rgb: (H, W, 3) uint8 image (not modified).
      pix: (K, 2) [u, v] pixel of each slot's cluster centre.
      valid: (K,) bool; only valid slots are drawn.
      regions: optional (H, W) int slot id per pixel, -1 elsewhere (see the module docstring).
    Returns:
      image: (H, W, 3) uint8 copy with the marks.
      labels: letters of the valid slots in slot order (see ``mark_labels``).
    """
    image = _image(rgb).copy()
    return image, _draw_into(image, pix, valid, regions)


def draw_marks_batch(rgb, pix, valid, regions=None):
    """Set-of-marks images of a batch of frames (``draw_marks`` per frame, one output array).

    Args:
      rgb: (B, H, W, 3) uint8.  pix: (B, K, 2).  valid: (B, K) bool.
      regions: optional (B, H, W) int slot ids, -1 elsewhere.
    Returns:
      images: (B, H, W, 3) uint8 (a copy).  labels: B lists of letters.
    """
    images = _image(rgb, batched=True).copy()
    pix, valid = np.asarray(pix), np.asarray(valid, bool)
    b = len(images)
    if pix.shape[:1] != (b,) or valid.shape[:1] != (b,) or (
            regions is not None and np.shape(regions)[:1] != (b,)):
        raise ValueError(f"pix, valid (and regions) need the batch size {b} of rgb first; got "
                         f"{pix.shape}, {valid.shape}"
                         f"{'' if regions is None else ', ' + str(np.shape(regions))}")
    labels = [_draw_into(images[i], pix[i], valid[i], None if regions is None else regions[i])
              for i in range(b)]
    return images, labels


def _tag(image, text: str) -> None:
    """Writes ``text`` in black on a white box at the top-left corner, in place."""
    size = max(14, int(round(0.15 * min(image.shape[:2]))))  # box height, px
    thick = max(1, size // 8)
    (_, th), _ = cv2.getTextSize(text, _FONT, 1.0, thick)
    scale = 0.6 * size / max(th, 1)
    (tw, th), _ = cv2.getTextSize(text, _FONT, scale, thick)
    pad = max(2, size // 5)
    cv2.rectangle(image, (0, 0), (tw + 2 * pad, th + 2 * pad), _WHITE, thickness=-1)
    cv2.putText(image, text, (pad, pad + th), _FONT, scale, _BLACK, thick, cv2.LINE_AA)


def history_frames(frames, scale: float = 0.5) -> list[np.ndarray]:
    """Recent keyframes for the history-augmented query, downscaled and tagged.

    Args:
      frames: sequence of (H, W, 3) uint8 keyframes, oldest first (sizes may differ).
      scale: size factor in (0, 1].
    Returns:
      images, oldest first, each about (H * scale, W * scale, 3) uint8 and tagged "t-k", where
      the last (most recent) frame is "t-1".
    """
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"scale must be in (0, 1], got {scale}")
    out = []
    for n, frame in enumerate(frames):
        frame = _image(frame, f"frames[{n}]")
        size = (max(1, round(frame.shape[1] * scale)), max(1, round(frame.shape[0] * scale)))
        small = np.ascontiguousarray(cv2.resize(frame, size, interpolation=cv2.INTER_AREA))
        _tag(small, f"t-{len(frames) - n}")
        out.append(small)
    return out


def encode_jpeg(image, quality: int = 90) -> bytes:
    """JPEG bytes of an RGB uint8 image (OpenCV encodes BGR, hence the channel swap)."""
    bgr = cv2.cvtColor(_image(image, "image"), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()
