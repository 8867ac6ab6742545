"""Episode videos (experiments/studies/episode_video.py) of a tiny run folder: the MP4 is H.264 in
yuv420p with its index first (what browsers play) and reads back with its frame count and
size, the replay reproduces the results.jsonl row, the camera moves, and ``ofjax report
--videos`` writes and links the video; a bad row or a missing PyAV is a one-line error."""
from __future__ import annotations

import json
import os
import struct
import sys

import av
import cv2
import numpy as np
import pytest

from experiments import cli

from experiments.eval import report

from experiments.studies import episode_video
from experiments.eval.runner import RunConfig, run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("ev") / "run")
    # test_sweep's tiny runs (TINY there): one compiled program for both (the session's
    # compilation cache, conftest)
    run(RunConfig(episodes=2, max_steps=24, width=64, height=48, plots=0, progress=False,
                  out=out))
    return out


@pytest.fixture(scope="module")
def video(run_dir, tmp_path_factory):
    path = str(tmp_path_factory.mktemp("vid") / "episode_0001.mp4")
    return episode_video.episode_video(run_dir, 1, path)


def read_frames(path: str) -> list[np.ndarray]:
    cap = cv2.VideoCapture(path)
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return frames


def top_level_boxes(path: str) -> list[str]:
    """The MP4's top-level box types in file order (ISO/IEC 14496-12: 32-bit size, type)."""
    with open(path, "rb") as f:
        data = f.read()
    boxes, at = [], 0
    while at + 8 <= len(data):
        size, kind = struct.unpack(">I4s", data[at:at + 8])
        if size == 1:  # 64-bit size after the type
            size = struct.unpack(">Q", data[at + 8:at + 16])[0]
        boxes.append(kind.decode())
        at += size if size else len(data)
    return boxes


def stream_info(path: str) -> dict:
    """Codec, pixel format, size and the decoded frames (RGB) of the MP4's video stream."""
    with av.open(path) as c:
        s = c.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(s)]
        return dict(codec=s.codec_context.name, pix_fmt=s.codec_context.pix_fmt,
                    size=(s.codec_context.width, s.codec_context.height), frames=frames)


def test_write_video_is_h264_a_browser_plays(tmp_path):
    """Synthetic frames (no episode): H.264, yuv420p, moov before mdat, every frame back."""
    frames = []
    for t in range(9):  # a grey ramp with a moving dark square, BGR
        f = np.tile(np.linspace(60, 220, 64, dtype=np.uint8)[None, :, None], (48, 1, 3))
        f[10:26, 4 * t:4 * t + 16] = (20, 40, 200)
        frames.append(f)
    path = str(tmp_path / "v.mp4")
    episode_video.write_video(frames, path, fps=6)
    info = stream_info(path)
    assert (info["codec"], info["pix_fmt"], info["size"]) == ("h264", "yuv420p", (64, 48))
    assert len(info["frames"]) == len(frames)
    for got, want in zip(info["frames"], frames):
        assert np.abs(got.astype(int) - want[..., ::-1].astype(int)).mean() < 4.0
    boxes = top_level_boxes(path)
    assert boxes.index("moov") < boxes.index("mdat"), boxes  # faststart
    with pytest.raises(ValueError, match="even frame size, got 63x48"):
        episode_video.write_video([f[:, :63] for f in frames], str(tmp_path / "odd.mp4"))


def test_missing_pyav_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    run.mkdir()
    report.append_jsonl(str(run / "results.jsonl"), [dict(
        episode_id="0", scene_id="s", object_category="chair", success=1, spl=0.5,
        soft_spl=0.5, distance_to_goal=0.0, failure_mode="success", vlm="oracle")])
    monkeypatch.setitem(sys.modules, "av", None)  # `import av` raises ImportError
    out = tmp_path / "report"
    assert cli.main(["report", str(run), "--out", str(out), "--videos", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ofjax: error: episode videos need PyAV") and "\n" not in err
    assert "pip install 'ofjax[video]'" in err
    assert not out.exists()  # refused before report.md is written


def test_video_reads_back(video, run_dir):
    assert os.path.isfile(video["path"])
    with open(os.path.join(run_dir, "results.jsonl")) as f:
        row = [json.loads(line) for line in f][1]
    assert video["steps"] == row["num_steps"]
    assert video["frames"] == row["num_steps"] + 1  # a frame per step, then the final view
    frames = read_frames(video["path"])
    assert len(frames) == video["frames"]
    w, h = video["size"]
    assert all(f.shape == (h, w, 3) for f in frames)
    info = stream_info(video["path"])
    assert (info["codec"], info["pix_fmt"], info["size"]) == ("h264", "yuv420p", (w, h))
    assert len(info["frames"]) == video["frames"] and w % 2 == h % 2 == 0


def test_replay_matches_results(video):
    assert video["matches_results"] is True
    assert video["replay"] == "single"  # one episode reproduces its batch's row on CPU


def test_frames_change(video):
    frames = read_frames(video["path"])
    view_w = frames[0].shape[1] // 3  # inside the RGB panel on the left
    diffs = [np.abs(a[:300, :view_w].astype(int) - b[:300, :view_w].astype(int)).mean()
             for a, b in zip(frames, frames[1:])]
    assert sum(d > 1.0 for d in diffs) >= len(diffs) // 2  # the camera moves most steps


def test_report_videos(run_dir, tmp_path):
    out = str(tmp_path / "report")
    assert cli.main(["report", run_dir, "--out", out, "--videos", "1"]) == 0
    name = "video_run_episode_0001.mp4"
    assert len(read_frames(os.path.join(out, name))) > 1
    with open(os.path.join(out, "report.md")) as f:
        md = f.read()
    assert "## 7. Episode videos" in md and f"]({name})" in md
    assert "matches results.jsonl" in md and "DOES NOT" not in md


@pytest.mark.parametrize("videos, message", [("5", "no row 5"), ("x", "bad --videos")])
def test_report_bad_rows(run_dir, tmp_path, capsys, videos, message):
    out = str(tmp_path / "report")
    assert cli.main(["report", run_dir, "--out", out, "--videos", videos]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and err.startswith("ofjax: error:")
    assert not os.path.exists(out)  # checked before anything is written


def test_bad_folders(tmp_path, run_dir):
    with pytest.raises(ValueError, match="no config.json"):
        episode_video.episode_video(str(tmp_path), 0, str(tmp_path / "v.mp4"))
    with pytest.raises(ValueError, match="no row 2"):
        episode_video.episode_video(run_dir, 2, str(tmp_path / "v.mp4"))
    ext = tmp_path / "ext"
    ext.mkdir()
    with open(os.path.join(run_dir, "config.json")) as f:
        config = json.load(f)
    config["run"].update(vlm=["openai"], vlm_url="http://localhost:8000/v1", vlm_model="m")
    (ext / "config.json").write_text(json.dumps(config))
    (ext / "results.jsonl").write_text(open(os.path.join(run_dir, "results.jsonl")).read())
    with pytest.raises(ValueError, match="external-VLM run"):
        episode_video.episode_video(str(ext), 0, str(tmp_path / "v.mp4"))


def test_run_config_round_trip():
    cfg = RunConfig(episodes=2, vlm=("oracle", "semantic"), manager=(("tau_merge", 1.5),),
                    grid=({"tau_merge": 1.2}, {"tau_merge": 1.8}), categories=("plant",))
    stored = json.loads(json.dumps({"run": cfg.__dict__}, default=str))
    assert episode_video.run_config(stored) == cfg
