"""``visform run --video``: valid files with the frames expected, each instant drawn once, the quality option,
atomic files (an interrupted encode leaves none that looks complete), and the report's size limit."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("cv2")
pytest.importorskip("imageio_ffmpeg")

import cv2  # noqa: E402

from paths import ROOT  # noqa: E402
from visform import scenario as scn  # noqa: E402
from visform.sim import simulate  # noqa: E402
from visform.vision import video  # noqa: E402


def decoded(path) -> list[np.ndarray]:
    """Every frame of a video as OpenCV's own decoder reads it (RGB), independent of the writer."""
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
    cap.release()
    return frames


def test_scene_videos_are_valid_with_one_frame_per_sample_and_each_view_rendered_once(tmp_path, monkeypatch):
    s = scn.load(ROOT / "scenarios" / "leader_observer.toml", ["duration=1.0"])  # two followers, 640 x 480
    res = simulate(s)
    from visform.vision.render import Renderer

    renders = []
    real = Renderer.render_scene
    monkeypatch.setattr(Renderer, "render_scene", lambda self, *a, **k: renders.append(1) or real(self, *a, **k))
    files = video.save_videos(res, tmp_path, ball_radius=s.spec.measurement.ball_radius, scene=s.scene())
    n = len(video.sample_indices(res, 25.0))
    nF = len(res.formation.followers)
    assert n == 26 and nF == 2
    assert len(renders) == nF * n  # each follower's view of each instant once (it was nF * nF * n)
    assert sorted(files) == ["camera_F1", "camera_F2", "formation"]
    for name, p in files.items():
        frames = decoded(p)
        assert len(frames) == n, name
        assert frames[0].shape == ((500, 800, 3) if name == "formation" else (480, 640, 3))
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_the_encoded_frames_are_the_drawn_ones(tmp_path):
    """Decoded frames match the frames handed in (lossy: a small mean error), in order."""
    res = simulate(scn.load(ROOT / "scenarios" / "paper_case1_50hz.toml", ["duration=1.0"]))
    drawn = list(video.camera_frames(res, 0))
    got = decoded(video.write_mp4(tmp_path / "a.mp4", drawn, fps=25.0))
    assert len(got) == len(drawn)
    err = [np.abs(a.astype(int) - b).mean() for a, b in zip(got, drawn)]
    assert max(err) < 3.0, err
    # and not vacuous: a frame against its neighbour differs more than against itself (the ball moves, t changes)
    assert np.abs(got[0].astype(int) - drawn[-1]).mean() > 0 or not np.array_equal(drawn[0], drawn[-1])


def noisy_frames(seed: int, n: int = 20) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    base = np.zeros((240, 320, 3), np.uint8)
    cv2.circle(base, (160, 120), 40, (255, 110, 20), -1, cv2.LINE_AA)
    return [np.clip(np.roll(base, 3 * k, axis=1) + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)
            for k in range(n)]


def test_the_quality_option_trades_size_for_fidelity(tmp_path):
    """Lower CRF: a larger file and decoded frames nearer the drawn ones (a run's own camera views)."""
    res = simulate(scn.load(ROOT / "scenarios" / "paper_case1_50hz.toml", ["duration=1.0"]))
    frames = list(video.camera_frames(res, 0))
    sizes, errs = {}, {}
    for crf in (12, 28, 44):
        p = video.write_mp4(tmp_path / f"q{crf}.mp4", frames, fps=25.0, crf=crf)
        sizes[crf] = p.stat().st_size
        got = decoded(p)
        assert len(got) == len(frames)
        errs[crf] = float(np.mean([np.abs(a.astype(int) - b).mean() for a, b in zip(got, frames)]))
    assert sizes[12] > 2 * sizes[28] > 2 * 2 * sizes[44], sizes
    assert errs[12] < errs[28] < errs[44], errs
    with pytest.raises(ValueError, match="CRF"):
        video.Mp4Writer(tmp_path / "bad.mp4", 25.0, crf=52)


def test_the_cli_quality_option_is_checked_and_passed_on(tmp_path):
    from typer.testing import CliRunner

    from visform.cli import app

    runner = CliRunner()
    args = ["run", str(ROOT / "scenarios" / "paper_case1_50hz.toml"), "--set", "duration=0.6", "--no-figures",
            "--video"]
    bad = runner.invoke(app, [*args, "--video-quality", "60", "--out", str(tmp_path / "x")])
    assert bad.exit_code == 2 and not (tmp_path / "x").exists()
    sizes = {}
    for q in (15, 40):
        r = runner.invoke(app, [*args, "--video-quality", str(q), "--out", str(tmp_path / f"q{q}")])
        assert r.exit_code == 0, r.output
        sizes[q] = (tmp_path / f"q{q}" / "camera_follower.mp4").stat().st_size
    assert sizes[15] > 2 * sizes[40], sizes


class Boom(Exception):
    pass


def test_an_interrupted_encode_leaves_the_old_file_or_none(tmp_path):
    frames = noisy_frames(1)

    def broken():
        yield from frames[:10]
        raise Boom

    with pytest.raises(Boom):
        video.write_mp4(tmp_path / "new.mp4", broken(), fps=25.0)
    assert list(tmp_path.iterdir()) == []
    old = video.write_mp4(tmp_path / "old.mp4", frames[:3], fps=25.0).read_bytes()
    with pytest.raises(Boom):
        video.write_mp4(tmp_path / "old.mp4", broken(), fps=25.0)
    assert (tmp_path / "old.mp4").read_bytes() == old and [p.name for p in tmp_path.iterdir()] == ["old.mp4"]


def test_an_encoder_failure_is_raised_and_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(video.Mp4Writer.__init__, "__defaults__", (video.DEFAULT_CRF, "no-such-preset"))
    with pytest.raises(Exception, match="(?i)ffmpeg|preset|pipe"):
        video.write_mp4(tmp_path / "a.mp4", noisy_frames(2, 40), fps=25.0)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="first was"):
        video.write_mp4(tmp_path / "b.mp4", [np.zeros((8, 8, 3), np.uint8), np.zeros((8, 10, 3), np.uint8)], 5.0)
    assert list(tmp_path.iterdir()) == []


KILLED = """
import sys, numpy as np
from visform.vision.video import write_mp4
def frames():
    rng = np.random.default_rng(0)
    for k in range(100000):
        if k == 5:
            print("writing", flush=True)
        yield rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
write_mp4(sys.argv[1], frames(), fps=25.0)
"""


def test_a_killed_encode_leaves_nothing_under_the_name(tmp_path):
    """SIGKILL mid-encode (no clean-up runs): only a hidden temporary file, never ``a.mp4``."""
    p = subprocess.Popen([sys.executable, "-c", KILLED, str(tmp_path / "a.mp4")], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None and p.stdout.readline().startswith("writing")
    time.sleep(0.5)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    time.sleep(0.2)
    names = [q.name for q in tmp_path.iterdir()]
    assert "a.mp4" not in names and all(n.startswith(".a.mp4.") for n in names), names


def test_the_report_links_videos_past_the_size_limit(tmp_path):
    from typer.testing import CliRunner

    from visform import report as rp
    from visform.cli import app

    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["run", str(ROOT / "scenarios" / "paper_case1_50hz.toml"), "--set", "duration=0.5",
                                 "--no-figures", "--out", str(run)])
    assert r.exit_code == 0, r.output
    one, total = rp.EMBED_VIDEO_MAX_BYTES, rp.EMBED_VIDEOS_MAX_BYTES
    sizes = {"camera_a.mp4": one, "camera_b.mp4": one + 1, "camera_c.mp4": total - one, "camera_d.mp4": 1}
    for name, n in sizes.items():
        (run / name).write_bytes(b"\0" * n)
    text = rp.build(run)
    assert text.count("data:video/mp4;base64,") == 2  # a (at the limit) and c (filling the budget exactly)
    assert 'href="camera_b.mp4"' in text and 'href="camera_d.mp4"' in text  # over one, past the budget
    assert 'href="camera_a.mp4"' not in text and 'href="camera_c.mp4"' not in text
    assert len(text) < 1.4 * (one + total - one) + 200_000  # the linked ones add only a line each


def test_an_encoder_failing_as_it_finishes_is_raised_without_a_hang(tmp_path, monkeypatch):
    """ffmpeg's error at the end (after the last frame) reaches the caller; the file is removed."""
    real = video._writer_module()

    class Failing:
        @staticmethod
        def write_frames(*a, **k):
            gen = real.write_frames(*a, **k)

            def wrapped():
                item = yield
                gen.send(None)
                try:
                    while True:
                        gen.send(item)
                        item = yield
                except GeneratorExit:
                    gen.close()
                    raise OSError("ffmpeg failed while finishing") from None

            return wrapped()

    monkeypatch.setattr(video, "_writer_module", lambda: Failing)
    with pytest.raises(OSError, match="finishing"):
        video.write_mp4(tmp_path / "a.mp4", noisy_frames(3, 5), fps=25.0)
    assert list(tmp_path.iterdir()) == []


def test_a_lens_cameras_views_mark_the_ball_where_the_raw_image_has_it(monkeypatch):
    """scenarios/turtlebot_v.toml (k1 = -0.28): the views are the raw images, so the detection (a pinhole pixel) is
    marked through the lens, on the candidate it is (the candidates are found in the raw image), and the truth too."""
    s = scn.load(ROOT / "scenarios" / "turtlebot_v.toml", ["duration=0.3"])
    res = simulate(s)
    cam = res.formation.camera
    assert cam.distorted
    seen = []
    monkeypatch.setattr(video, "annotate_candidates", lambda img, ann, det, truth=None: seen.append((ann, det, truth)))
    for _ in video.scene_views(res, s.scene(), ball_radius=s.spec.measurement.ball_radius):
        pass
    found = [(ann, det, truth) for ann, det, truth in seen if det.found]
    assert found
    for ann, det, truth in found:
        gap = min(float(np.hypot(*(c.center - det.center))) for c in ann.candidates)
        assert gap < 0.5, gap  # it was the pinhole pixel, 6-11 px off the raw ball
        assert np.hypot(*(cam.undistort(truth) - cam.undistort(det.center))) < 1.0
