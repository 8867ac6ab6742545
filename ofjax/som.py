"""Set-of-marks images: letters at frontier-cluster centres, drawn with OpenCV on the host.

The VLM is asked about each lettered mark (``ofjax.prompts``). Small open models misread small or
low-contrast tags, so every mark is a large filled white disc with a black ring and a bold black
letter, sized from the image, and kept wholly inside the image.
"""
from __future__ import annotations

import string

import cv2
import numpy as np

LETTERS = string.ascii_uppercase
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_WHITE = (255, 255, 255)
_BLACK = (0, 0, 0)


def mark_radius(image_hw) -> int:
    """Disc radius in pixels for an image of (H, W): 5% of the short side, at least 9 px."""
    return max(9, int(round(0.05 * min(image_hw))))


def _ring(radius: int) -> int:
    """Thickness of the black ring around a disc, px."""
    return max(2, radius // 8)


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


def mark_centre(p, image_hw, radius: int) -> tuple[int, int]:
    """Integer (x, y) of a mark at pixel p = [u, v], clamped so the ring stays inside."""
    h, w = image_hw
    margin = radius + _ring(radius)  # half the ring sits outside the disc
    x = int(np.clip(round(float(p[0])), margin, w - 1 - margin))
    y = int(np.clip(round(float(p[1])), margin, h - 1 - margin))
    return x, y


def _draw_one(image, letter: str, centre, radius: int) -> None:
    """Draws one disc-and-letter mark in place."""
    cv2.circle(image, centre, radius, _WHITE, thickness=-1, lineType=cv2.LINE_AA)
    cv2.circle(image, centre, radius, _BLACK, thickness=_ring(radius), lineType=cv2.LINE_AA)
    # Scale the font so the glyph fills about 65% of the disc's height.
    thick = max(1, radius // 6)
    (tw, th), _ = cv2.getTextSize(letter, _FONT, 1.0, thick)
    scale = 1.3 * radius / max(th, 1)
    (tw, th), _ = cv2.getTextSize(letter, _FONT, scale, thick)
    org = (centre[0] - tw // 2, centre[1] + th // 2)
    cv2.putText(image, letter, org, _FONT, scale, _BLACK, thick, cv2.LINE_AA)


def draw_marks(rgb, pix, valid):
    """Set-of-marks image of one frame.

    Args:
      rgb: (H, W, 3) uint8 image (not modified).
      pix: (K, 2) [u, v] pixel of each slot's cluster centre.
      valid: (K,) bool; only valid slots are drawn.
    Returns:
      image: (H, W, 3) uint8 copy with the marks.
      labels: letters of the valid slots in slot order (see ``mark_labels``).
    """
    image = np.ascontiguousarray(np.asarray(rgb, np.uint8)).copy()
    pix = np.asarray(pix, np.float64)
    valid = np.asarray(valid, bool)
    labels = mark_labels(valid)
    radius = mark_radius(image.shape[:2])
    for letter, slot in zip(labels, np.flatnonzero(valid)):
        _draw_one(image, letter, mark_centre(pix[slot], image.shape[:2], radius), radius)
    return image, labels


def encode_jpeg(image, quality: int = 90) -> bytes:
    """JPEG bytes of an RGB uint8 image (OpenCV encodes BGR, hence the channel swap)."""
    bgr = cv2.cvtColor(np.asarray(image, np.uint8), cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()
