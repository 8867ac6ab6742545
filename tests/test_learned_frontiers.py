"""FrontierNet's preprocessing and decoding, and the learned-frontier post-processing, against
PIL (what the original calls), plain NumPy / cv2 references (``ofjax.reference.frontiernet``)
and scene-level expectations.

* Resize + centre crop: bit-identical to PIL's 8-bit bicubic for RGB, within float rounding of
  its float path for depth; the crop's intrinsics and ``crop_to_frame`` agree with projecting
  through the frame's intrinsics.
* Decoding, Sobel, edge samples, clustering and the robust gain: jitted vs reference on random
  scenes (depths on a 1/8 m grid, so the gradients are exact in both and masks and integer
  features must match exactly).
* A doorway seen by an "oracle network" (the geometric detector's frontier pixels, dilated as
  the distance-field band): the learned slots lie beyond the door and point through it.
* ``detect`` end to end with a tiny random network: slots equal the step-by-step pipeline,
  slot pixels and positions agree through the frame's intrinsics, g_min does not retrace.
"""
from __future__ import annotations

import dataclasses

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from ofjax import camera
from ofjax import frontiernet as fn
from ofjax import frontiers as geometric
from ofjax import learned_frontiers as lf
from ofjax.reference import frontiernet as ref
from test_frontiers import closed_room, doorway_scene, intrinsics, pose, random_scene, render

CFG = fn.FrontierNetConfig()
POST = lf.LearnedFrontierConfig()
edges_jit = jax.jit(lf.edge_samples, static_argnames="cfg")
cluster_jit = jax.jit(lf.cluster, static_argnames=("size", "cfg"))
from_prediction_jit = jax.jit(lf.from_prediction, static_argnames="cfg")


def pil_crop(image: np.ndarray, cfg=CFG) -> np.ndarray:
    """The original's resize_centercrop_img: PIL bicubic to int(size * scale), then
    torchvision's centre crop."""
    h, w = image.shape[:2]
    scale = max(cfg.input_size / h, cfg.input_size / w) + cfg.scale_margin
    out = np.asarray(Image.fromarray(image).resize((int(w * scale), int(h * scale)),
                                                   Image.BICUBIC))
    s = cfg.input_size
    top = int(round((out.shape[0] - s) / 2.0))
    left = int(round((out.shape[1] - s) / 2.0))
    return out[top:top + s, left:left + s]


def filled(depth: np.ndarray) -> np.ndarray:
    """Depth with no return read as max_depth, as ``frontiernet.crop_frames`` does."""
    return np.where(depth > 0, depth, CFG.max_depth).astype(np.float32)


def grid_depth(depth: np.ndarray) -> np.ndarray:
    """``filled`` rounded to 1/8 m, so Sobel sums are exact in float32."""
    return (np.round(filled(depth) * 8.0) / 8.0).astype(np.float32)


def random_prediction(rng, s):
    """A random frontier mask and per-pixel gains (m^3, some below and above 1 m^3)."""
    mask = rng.random((s, s)) < 0.4
    gain = rng.choice(np.array([0.0, 0.09, 0.5, 2.0, 10.0], np.float32), (s, s))
    return mask, np.where(mask, gain, 0.0).astype(np.float32)


def as_dict(es: lf.EdgeSamples) -> dict:
    return {f.name: np.asarray(getattr(es, f.name)) for f in dataclasses.fields(es)}


# --- preprocessing ---------------------------------------------------------------------------


@pytest.mark.parametrize("hw", [(480, 640), (240, 320), (300, 250)])
def test_resize_crop_matches_pil(hw):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (2,) + hw + (3,), dtype=np.uint8)
    depth = rng.uniform(0.5, 5.0, (2,) + hw).astype(np.float32)
    got_rgb, got_depth = fn.crop_frames(rgb, depth, CFG)
    assert got_rgb.shape == (2, 320, 320, 3) and got_depth.shape == (2, 320, 320)
    np.testing.assert_array_equal(got_rgb, np.stack([pil_crop(x) for x in rgb]))
    np.testing.assert_allclose(got_depth, np.stack([pil_crop(d) for d in depth]), atol=1e-5)


def test_preprocess_matches_numpy():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (2, 480, 640, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 4.0, (2, 480, 640)).astype(np.float32)
    depth[:, :60] = 0.0  # no return: reads as max_depth, the far end of the range
    K = intrinsics(640, 480)
    rgbd, K_crop = fn.preprocess(rgb, depth, K, CFG)
    for i in range(2):
        d = pil_crop(np.where(depth[i] > 0, depth[i], CFG.max_depth).astype(np.float32))
        d = (d - d.min()) / (d.max() - d.min() + 1e-6)
        want = np.concatenate([pil_crop(rgb[i]) / np.float32(255.0), d[..., None]], -1)
        np.testing.assert_allclose(rgbd[i], want, atol=2e-6)
    assert rgbd.dtype == jnp.float32 and float(rgbd[..., 3].max()) > 0.99
    # A camera-frame point lands on the crop where the frame's projection, resized and
    # shifted, puts it.
    sh, sw, top, left = fn.crop_geometry(480, 640, CFG)
    p = np.c_[rng.uniform(-1, 1, (20, 2)), rng.uniform(1, 5, 20)]
    frame = (p[:, :2] / p[:, 2:]) * [K[0, 0], K[1, 1]] + K[:2, 2]
    crop = (p[:, :2] / p[:, 2:]) * np.diag(K_crop)[:2] + K_crop[:2, 2]
    np.testing.assert_allclose(crop, frame * [sw / 640, sh / 480] - [left, top], atol=1e-3)
    # The original's rounder factor: the same within a pixel's share of the crop width.
    scale = 320 / 480 + CFG.scale_margin
    np.testing.assert_allclose(K_crop[0, 0], K[0, 0] * scale, rtol=1 / sw)
    # crop_to_frame is the inverse mapping, in pixel indices (centres at index + 0.5).
    back = fn.crop_to_frame(jnp.asarray(crop - 0.5, jnp.float32), (480, 640), CFG)
    np.testing.assert_allclose(back, frame - 0.5, atol=2e-3)
    batched = fn.crop_intrinsics(np.stack([K, 2 * K]), (480, 640), CFG)
    np.testing.assert_allclose(batched[0], K_crop, rtol=1e-6)


# --- decoding --------------------------------------------------------------------------------


def test_gain_volumes_and_decode_match_reference():
    units = fn.gain_volumes(CFG) / CFG.gain_unit
    assert units[0] == 0.0 and units.shape == (11,)
    np.testing.assert_allclose(units[[1, 10]], [np.sqrt(2 * 51) - 1, np.sqrt(2501 * 3501) - 1],
                               rtol=1e-6)  # 9.1 and 2958 units: 0.091 and 29.58 m^3
    assert np.all(np.diff(units) > 0)
    rng = np.random.default_rng(2)
    df = rng.uniform(0.0, 8.0, (2, 32, 32)).astype(np.float32)
    logits = rng.normal(size=(2, 32, 32, 11)).astype(np.float32)
    mask, gain = fn.decode(df, logits, CFG)
    want_mask, want_gain = ref.decode(df, logits, CFG)
    np.testing.assert_array_equal(mask, want_mask)
    assert 0.1 < want_mask.mean() < 0.9  # d < 0.3 m where y > log(10 / 0.3) = 3.5
    np.testing.assert_allclose(gain, want_gain, rtol=1e-6)


# --- post-processing against the reference -----------------------------------------------------


def test_sobel_matches_cv2():
    rng = np.random.default_rng(3)
    img = np.round(rng.uniform(0.5, 5.0, (40, 56)) * 8) / 8
    img = img.astype(np.float32)
    for size in (3, 9):
        gx, gy = lf.sobel(img, size)
        np.testing.assert_array_equal(gx, cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=size))
        np.testing.assert_array_equal(gy, cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=size))
    kx, ky = cv2.getDerivKernels(1, 0, 9)
    smooth, deriv = lf.sobel_kernels(9)
    np.testing.assert_array_equal(deriv, kx.ravel())
    np.testing.assert_array_equal(smooth, ky.ravel())


@pytest.fixture(scope="module")
def random_frames():
    """[(edge samples (jitted), reference dict)] of three random 64 x 64 scenes."""
    out = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        boxes, T = random_scene(rng)
        K = intrinsics(64, 64)
        depth = grid_depth(render(boxes, T, K, 64, 64))
        mask, gain = random_prediction(rng, 64)
        es = edges_jit(mask, gain, depth, T, K, POST)
        out.append((es, ref.edge_samples(mask, gain, depth, T, K, POST)))
    return out


def test_edge_samples_match_reference(random_frames):
    for es, want in random_frames:
        got = as_dict(es)
        assert got["keep"].shape == (32, 32) and 50 < got["keep"].sum() < 1024
        for key in ("keep", "u", "v", "gain", "depth"):
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
        for key in ("direction", "heading", "points"):
            np.testing.assert_allclose(got[key], want[key], atol=1e-5, err_msg=key)


@pytest.mark.parametrize("g_min", [0.0, 1.0])
def test_clusters_match_reference(random_frames, g_min):
    for es, _ in random_frames:
        got = jax.tree.map(np.asarray, cluster_jit(es, 64, POST, g_min))
        want = ref.cluster(as_dict(es), 64, POST, g_min)
        np.testing.assert_array_equal(got.valid, want["valid"])
        np.testing.assert_array_equal(got.pix, want["pix"])
        np.testing.assert_allclose(got.gain, want["gain"], rtol=1e-6)
        np.testing.assert_allclose(got.pos, want["pos"], atol=1e-5)
        np.testing.assert_allclose(got.heading, want["heading"], atol=1e-5)
        assert got.valid.sum() >= 3


def test_pixel_buffer_cap_matches_reference(random_frames):
    es, _ = random_frames[0]
    cfg = dataclasses.replace(POST, max_pixels=40)
    got = jax.tree.map(np.asarray, jax.jit(lf.cluster, static_argnums=(1, 2))(es, 64, cfg, 0.0))
    want = ref.cluster(as_dict(es), 64, cfg, 0.0)
    np.testing.assert_array_equal(got.valid, want["valid"])
    np.testing.assert_array_equal(got.pix, want["pix"])
    last = np.flatnonzero(np.asarray(es.keep).ravel())[39]  # the buffer's last pixel
    assert np.all(got.pix[got.valid, 1] <= np.asarray(es.v).ravel()[last])


def test_robust_gain_matches_reference():
    rng = np.random.default_rng(4)
    sizes = [1, 3, 9, 10, 11, 17, 40, 0, 5, 23, 2]
    assign = np.concatenate([np.full(n, c) for c, n in enumerate(sizes)] + [np.full(7, 11)])
    gain = rng.choice(fn.gain_volumes(CFG), len(assign)).astype(np.float32)
    order = rng.permutation(len(assign))
    got = lf.robust_gain(jnp.asarray(gain[order]), jnp.asarray(assign[order]),
                         jnp.asarray(sizes), 11)
    want = [ref.robust_gain(gain[assign == c]) if n else 0.0 for c, n in enumerate(sizes)]
    np.testing.assert_allclose(got, want, rtol=1e-6)


# --- scenes ----------------------------------------------------------------------------------


def oracle_prediction(depth, T, K):
    """Geometric frontier pixels dilated into a band, as FrontierNet's d < 0.3 region; 2 m^3."""
    pf = geometric.pixel_frontiers(depth, T, K, geometric.FrontierConfig())
    band = cv2.dilate(np.asarray(pf.mask).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    return band, np.where(band, 2.0, 0.0).astype(np.float32)


def test_doorway_frontier_lies_beyond_the_door_and_points_through_it():
    s = 128
    K = intrinsics(s, s)
    for x, y, yaw in ((1.0, 0.0, 0.0), (1.5, -1.0, 0.4), (0.8, 1.2, -0.5)):
        T = pose(x, y, yaw)
        depth = render(doorway_scene(), T, K, s, s)
        band, gain = oracle_prediction(depth, T, K)
        got = jax.tree.map(np.asarray, from_prediction_jit(band, gain, filled(depth), T, K,
                                                           POST, 1.0))
        assert got.valid.any(), "no frontier through the doorway"
        for (px, py, _), heading in zip(got.pos[got.valid], got.heading[got.valid]):
            assert px > 4.0
            assert abs(y + (py - y) * (4.0 - x) / (px - x)) < 0.5  # seen through the opening
            assert np.cos(heading) > 0.5 and abs(y + np.tan(heading) * (4.0 - x)) < 0.5
        assert np.all(got.gain[got.valid] == 2.0)


def test_closed_room_yields_no_band_and_no_frontier():
    K = intrinsics(128, 128)  # the doorway's size: the compiled function is reused
    T = pose(1.5, 2.0, 1.0)
    depth = render(closed_room(), T, K, 128, 128)
    band, gain = oracle_prediction(depth, T, K)
    assert not band.any()
    got = from_prediction_jit(band, gain, filled(depth), T, K, POST, 1.0)
    assert not np.asarray(got.valid).any()


# --- detect ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_net():
    """A random resnet18 FrontierNet at 64 x 64, biased to mark frontiers with the top gain."""
    cfg = fn.FrontierNetConfig(input_size=64, encoder="resnet18")
    variables = fn.init_variables(jax.random.key(0), cfg=cfg)
    params = variables["params"]
    df_bias = params["df_head"]["out"]["bias"] + 5.0  # y > 3.5: decoded distance < 0.3 m
    gain_bias = params["gain_head"]["out"]["bias"].at[10].add(50.0)
    params = {**params, "df_head": {**params["df_head"], "out": {
                  **params["df_head"]["out"], "bias": df_bias}},
              "gain_head": {**params["gain_head"], "out": {
                  **params["gain_head"]["out"], "bias": gain_bias}}}
    return {**variables, "params": params}, cfg


@pytest.fixture(scope="module")
def frames():
    """Two 80 x 60 RGB-D keyframes of random rooms: (rgb, depth, T_wc, K)."""
    scenes = [random_scene(np.random.default_rng(s)) for s in (7, 8)]
    K = intrinsics(80, 60)
    T = np.stack([t for _, t in scenes])
    depth = np.stack([render(b, t, K, 80, 60) for b, t in scenes])
    rgb = np.random.default_rng(9).integers(0, 256, depth.shape + (3,), dtype=np.uint8)
    return rgb, depth, T, K


def test_detect_matches_the_pipeline_step_by_step(tiny_net, frames):
    variables, cfg = tiny_net
    rgb, depth, T, K = frames
    got = jax.tree.map(np.asarray, lf.detect(variables, rgb, depth, T, K, cfg))
    assert got.pix.shape == (2, 11, 2) and got.pos.shape == (2, 11, 3)
    assert got.valid.sum(1).min() >= 1

    rgbd, K_crop = fn.preprocess(rgb, depth, K, cfg)
    mask, gain = fn.decode(*fn.predict_jit(variables, rgbd, cfg=cfg), cfg)
    _, depth_crop = fn.crop_frames(rgb, depth, cfg)
    for i in range(2):
        want = from_prediction_jit(mask[i], gain[i], depth_crop[i], T[i], K_crop, POST,
                                   lf.G_MIN)
        np.testing.assert_array_equal(got.valid[i], want.valid)
        np.testing.assert_allclose(got.pos[i], want.pos, atol=1e-4)
        np.testing.assert_allclose(got.gain[i], want.gain, rtol=1e-6)
        n = int(want.valid.sum())
        frame_pix = fn.crop_to_frame(want.pix[:n], (60, 80), cfg)
        np.testing.assert_allclose(got.pix[i, :n], frame_pix, atol=1e-4)
        # The slot's position projects through the frame's intrinsics onto its pixel.
        u, v, front = camera.project(jnp.asarray(got.pos[i, :n]), T[i], K)
        np.testing.assert_allclose(np.stack([u, v], -1), got.pix[i, :n], atol=1e-2)
        assert np.asarray(front).all()


def test_detect_g_min_is_traced(tiny_net, frames):
    variables, cfg = tiny_net

    def valid(g_min):
        return np.asarray(lf.detect(variables, *frames, cfg, g_min=g_min).valid)

    counts = [int(valid(0.0).sum())]
    compiled = lf.detect._cache_size()
    counts += [int(valid(g).sum()) for g in (lf.G_MIN, 1e6)]
    assert lf.detect._cache_size() == compiled
    assert counts[0] >= counts[1] > 0 and counts[2] == 0
    per_frame = valid(jnp.array([lf.G_MIN, 1e6]))  # one g_min per frame, as a manager's
    np.testing.assert_array_equal(per_frame[0], valid(lf.G_MIN)[0])
    assert not per_frame[1].any()


def test_config_checks():
    with pytest.raises(ValueError, match="sobel_size"):
        lf.LearnedFrontierConfig(sobel_size=4)
    with pytest.raises(ValueError, match="network_frames"):
        lf.LearnedFrontierConfig(network_frames=0)
    with pytest.raises(ValueError, match="network_dtype"):
        lf.LearnedFrontierConfig(network_dtype="float16")
