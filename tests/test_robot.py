"""The on-robot Navigator: a simulator-recorded RGB-D + pose sequence replayed end to end
through the loopback chat server, compiled once, deterministic, and strict about its input."""
import json

import jax
import numpy as np
import pytest

from experiments.bench.chat_server import ChatServer
from ofjax.serving.openai_backend import OpenAIBackend, OpenAIConfig
from ofjax.serving.queue import VLMQueue
from robot import replay as rp
from robot.navigator import Navigator, NavigatorConfig
from sims.generator import toy_house
from sims.render import Camera, camera_pose, intrinsics, render

CAM = Camera(width=64, height=48)
FRAMES = 14


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A walk in the toy house: a full turn on the spot in the bedroom, then two steps east."""
    house = toy_house()
    poses = [(1.0, 2.8, np.radians(30.0 * i)) for i in range(12)]
    poses += [(1.0 + 0.25 * i, 2.8, 0.0) for i in (1, 2)]
    poses = np.asarray(poses, np.float32)
    assert len(poses) == FRAMES
    draw = jax.jit(lambda h, p: render(h, p, CAM))
    house = jax.tree.map(jax.numpy.asarray, house)
    frames = [draw(house, p) for p in poses]
    path = tmp_path_factory.mktemp("rec") / "walk.npz"
    np.savez(path, rgb=np.stack([np.asarray(f.rgb) for f in frames]),
             depth=np.stack([np.asarray(f.depth) for f in frames]),
             T_wc=np.stack([np.asarray(camera_pose(p, CAM)) for p in poses]),
             K=np.asarray(intrinsics(CAM), np.float32), goal=np.str_("plant"))
    return path


@pytest.fixture(scope="module")
def server():
    with ChatServer() as s:
        yield s


def _queue(server):
    backend = OpenAIBackend(OpenAIConfig(base_url=server.url, model="sim-vlm"))
    return VLMQueue(backend)


def test_replay_compiles_once_and_repeats(recording, server):
    rec = rp.load_recording(recording)
    with _queue(server) as queue:
        nav = Navigator(queue)
        first = rp.replay(nav, rec)
        asked = len(server.log)
        second = rp.replay(nav, rec)
        assert len(server.log) > asked  # the second replay asked the server again
        assert nav.compiled() == 2  # observe + decide, once each for all 28 frames
    assert [d.as_dict() for d in first] == [d.as_dict() for d in second]
    assert len(first) == FRAMES and first[0].keyframe and first[0].frontier_query
    assert sum(d.frontier_query for d in first) >= 2  # keyframes every 6 frames
    for d in first:
        assert d.action in (0, 1, 2, 3) and np.isfinite(d.goal).all()
        v, w = d.velocity
        assert (v > 0) == (d.action == 1) and (w != 0) == (d.action in (2, 3))


def test_replay_command_writes_decisions(recording, server, tmp_path):
    out = tmp_path / "decisions.jsonl"
    assert rp.main([str(recording), "--out", str(out), "--vlm-url", server.url,
                    "--vlm-model", "sim-vlm"]) == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["t"] for r in rows] == list(range(FRAMES))
    assert {"action", "action_name", "goal", "velocity", "stop"} <= set(rows[0])
    npz = tmp_path / "decisions.npz"
    assert rp.main([str(recording), "--out", str(npz), "--vlm-url", server.url,
                    "--vlm-model", "sim-vlm", "--no-wait"]) == 0
    with np.load(npz) as f:
        assert f["action"].shape == (FRAMES,) and f["goal"].shape == (FRAMES, 3)


def test_bad_input_is_rejected_with_a_reason(recording, server):
    rec = rp.load_recording(recording)
    rgb, depth, T, K = rec["rgb"][0], rec["depth"][0], rec["T_wc"][0], rec["K"]
    with _queue(server) as queue:
        nav = Navigator(queue, NavigatorConfig())
        cases = [
            ((rgb[..., :2], depth, T, K, "plant"), "rgb must be uint8"),
            ((rgb.astype(np.float32), depth, T, K, "plant"), "rgb must be uint8"),
            ((rgb, depth[:-1], T, K, "plant"), "depth must be"),
            ((rgb, depth, T[:3], K, "plant"), r"T_wc must be \(4, 4\)"),
            ((rgb, depth, np.where(np.eye(4) > 0, np.nan, T), K, "plant"), "non-finite"),
            ((rgb, depth, 2 * T, K, "plant"), "rigid"),
            ((rgb, depth, T, K[:2], "plant"), r"K must be \(3, 3\)"),
            ((rgb, depth, T, np.zeros((3, 3)), "plant"), "fx, fy > 0"),
            ((rgb, depth, T, K, ""), "non-empty"),
        ]
        for args, message in cases:
            with pytest.raises(ValueError, match=message):
                nav.step(*args)
        nav.step(rgb, depth, T, K, "plant")
        with pytest.raises(ValueError, match="one frame size"):
            nav.step(rgb[:-2], depth[:-2], T, K, "plant")
    bad = recording.parent / "bad.npz"
    np.savez(bad, rgb=rec["rgb"], depth=rec["depth"][:3], T_wc=rec["T_wc"], K=K)
    with pytest.raises(ValueError, match="missing goal"):
        rp.load_recording(bad)
