"""Video I/O: quad and separate layouts, lossless round trips, every error with its message."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from mvtrack.camera import Camera
from mvtrack.errors import VideoError
from mvtrack.rig import Layout, Rig
from mvtrack.video import LOSSLESS_CODECS, VideoSink, open_video

TILE = (48, 32)  # (w, h) of one view: small, fast


def make_rig(kind="quad", tiles=("cam1", "cam2", "cam3", "cam4"), n=4, size=TILE):
    cams = tuple(Camera(name=f"cam{i + 1}", size=size) for i in range(n))
    return Rig(fps=25.0, layout=Layout(kind, tuple(tiles) if kind == "quad" else ()), cameras=cams)


def views_for(frame: int, n: int = 4, size=TILE, seed: int = 0) -> list[np.ndarray]:
    """Distinct content per camera and frame: noise plus a camera/frame code in the corner."""
    w, h = size
    rng = np.random.default_rng(seed * 1000 + frame)
    out = []
    for k in range(n):
        v = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        v[:4, :4] = (40 * (k + 1), frame % 256, 7)
        out.append(v)
    return out


def write_quad(path, rig, n_frames, codec="ffv1"):
    with VideoSink(rig, path, codec=codec) as sink:
        for i in range(n_frames):
            sink.write(views_for(i, len(rig.cameras)))
    return path


def raw_video(path, size, n_frames, fourcc="FFV1", fps=25.0):
    wr = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*fourcc), fps, size, True)
    assert wr.isOpened()
    rng = np.random.default_rng(1)
    for _ in range(n_frames):
        wr.write(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8))
    wr.release()
    return str(path)


# ---- round trips -------------------------------------------------------------------
@pytest.mark.parametrize("codec", LOSSLESS_CODECS)
def test_quad_roundtrip_lossless(tmp_path, codec):
    rig = make_rig()
    path = write_quad(str(tmp_path / "quad.avi"), rig, 5, codec=codec)
    src = open_video(rig, path)
    assert src.n_frames == 5 and src.total_frames == 5
    assert src.fps == pytest.approx(25.0)
    got = list(src)
    assert len(got) == 5
    for i, views in enumerate(got):
        exp = views_for(i)
        assert len(views) == 4
        for v, e in zip(views, exp):
            assert v.shape == (TILE[1], TILE[0], 3) and v.dtype == np.uint8
            np.testing.assert_array_equal(v, e)


@pytest.mark.parametrize("codec,lossless,intra", [(c, True, True) for c in LOSSLESS_CODECS]
                         + [("mjpg", False, True), ("mp4v", False, False)])
def test_the_source_says_whether_its_codec_is_lossless(tmp_path, codec, lossless, intra):
    """What the tracker's foreground masks go by (TrackOptions.lossy_video, inter_frame_video):
    lossless codecs are named, anything else is lossy; motion JPEG codes each frame on its own,
    MPEG-4 part 2 does not."""
    rig = make_rig()
    path = write_quad(str(tmp_path / ("quad.mp4" if codec == "mp4v" else "quad.avi")), rig, 3, codec=codec)
    with open_video(rig, path) as src:
        assert src.lossless is lossless, src._inputs[0].fourcc
        assert src.intra_only is intra, src._inputs[0].fourcc
    # separate videos: lossless (intra only) only when every file is
    rig2 = make_rig(kind="separate")
    paths = [raw_video(tmp_path / f"c{i}.avi", TILE, 2, fourcc="FFV1" if i else "MJPG") for i in range(4)]
    with open_video(rig2, paths) as src:
        assert not src.lossless and src.intra_only
    with open_video(rig2, [paths[1]] * 4) as src:
        assert src.lossless and src.intra_only
    mp4 = write_quad(str(tmp_path / "inter.mp4"), rig, 2, codec="mp4v")
    with open_video(rig, [mp4]) as src:
        assert not src.intra_only


@pytest.mark.parametrize("fourcc,lossless", [("HFYU", True), ("FFVH", False)])
def test_a_lossless_codec_of_subsampled_chroma_is_lossy(tmp_path, fourcc, lossless):
    """OpenCV's writer gives HuffYUV frames in BGR and FFmpeg's HuffYUV variant (FFVH) frames in 4:2:0
    YUV: the first reproduces the frames bit for bit and is lossless, the second changes the colours at
    every colour edge and is not (still coded frame by frame)."""
    size = TILE
    path = raw_video(tmp_path / "v.avi", size, 2, fourcc=fourcc)
    rng = np.random.default_rng(1)
    first = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
    rig = make_rig(kind="separate")
    with open_video(rig, [path] * 4) as src:
        assert src.lossless is lossless and src.intra_only
        views = next(iter(src))
    assert np.array_equal(views[0], first) is lossless


def test_chroma_subsampled_reads_opencvs_pixel_format_tags():
    from mvtrack.video import chroma_subsampled

    def tag(b: bytes) -> int:
        return int.from_bytes(b, "little")

    for b in (b"I420", b"YV12", b"NV12", b"Y42B", b"YUY2", b"UYVY", b"Y3\x0b\x0a", b"Y3\x0a\x0a",
              b"Y4\x0b\x08", b"\x0a\x0b3Y"):
        assert chroma_subsampled(tag(b)), b
    for b in (b"444P", b"BGRA", b"BGR\x00", b"Y800", b"Y3\x00\x0a", b"Y4\x00\x0c"):
        assert not chroma_subsampled(tag(b)), b
    assert not chroma_subsampled(0) and not chroma_subsampled(-1) and not chroma_subsampled(1 << 40)


def test_quad_tile_order_and_camera_order(tmp_path):
    # Tiles listed out of camera order, one tile unused: views come back in
    # rig camera order, and the raw frame has each camera in its tile.
    rig = make_rig(tiles=("cam3", None, "cam1", "cam2"), n=3)
    path = write_quad(str(tmp_path / "q.avi"), rig, 2)
    cap = cv2.VideoCapture(path)
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape == (2 * TILE[1], 2 * TILE[0], 3)
    w, h = TILE
    exp = views_for(0, 3)
    np.testing.assert_array_equal(frame[:h, :w], exp[2])        # top-left: cam3
    np.testing.assert_array_equal(frame[:h, w:], 0)             # top-right: unused, black
    np.testing.assert_array_equal(frame[h:, :w], exp[0])        # bottom-left: cam1
    np.testing.assert_array_equal(frame[h:, w:], exp[1])        # bottom-right: cam2
    views = next(iter(open_video(rig, path)))
    for v, e in zip(views, exp):
        np.testing.assert_array_equal(v, e)


def test_quad_subset(tmp_path):
    rig = make_rig()
    path = write_quad(str(tmp_path / "q.avi"), rig, 3)
    sub = rig.subset(["cam4", "cam2"])
    for i, views in enumerate(open_video(sub, path)):
        exp = views_for(i)
        assert len(views) == 2
        np.testing.assert_array_equal(views[0], exp[3])
        np.testing.assert_array_equal(views[1], exp[1])


def test_start_and_max_frames(tmp_path):
    rig = make_rig()
    path = write_quad(str(tmp_path / "q.avi"), rig, 8)
    src = open_video(rig, path, start=5)
    assert src.n_frames == 3
    got = list(src.frames())
    assert [i for i, _ in got] == [5, 6, 7]
    for i, views in got:
        np.testing.assert_array_equal(views[0], views_for(i)[0])
    src = open_video(rig, path, start=2, max_frames=3)
    assert src.n_frames == 3
    assert [i for i, _ in src.frames()] == [2, 3, 4]
    # iterating again reopens from the start frame
    assert [i for i, _ in src.frames()] == [2, 3, 4]


def test_start_lossy_seek_is_exact(tmp_path):
    # mp4v has inter frames: the seek must still land on the requested frame.
    rig = make_rig()
    w, h = TILE
    path = str(tmp_path / "q.mp4")
    with VideoSink(rig, path, codec="mp4v") as sink:
        for i in range(30):
            sink.write([np.full((h, w, 3), 8 * i, np.uint8)] * 4)
    views = next(iter(open_video(rig, path, start=17)))
    assert abs(float(views[0].mean()) - 8 * 17) < 3


def test_separate_roundtrip(tmp_path):
    rig = make_rig("separate", n=3)
    paths = [str(tmp_path / f"cam{k + 1}.avi") for k in range(3)]
    with VideoSink(rig, paths) as sink:
        for i in range(4):
            sink.write(views_for(i, 3))
    src = open_video(rig, paths)
    assert src.n_frames == 4
    for i, views in enumerate(src):
        for v, e in zip(views, views_for(i, 3)):
            np.testing.assert_array_equal(v, e)
    # a subset takes the subset's files, in the subset's order
    sub = rig.subset(["cam3", "cam1"])
    views = next(iter(open_video(sub, [paths[2], paths[0]])))
    np.testing.assert_array_equal(views[0], views_for(0, 3)[2])
    np.testing.assert_array_equal(views[1], views_for(0, 3)[0])


def test_folders_of_images_are_read_as_videos(tmp_path):
    """Calibration photos or exported frames: a folder per camera (PNG exact, natural name order:
    frame 10 after frame 9) or a folder of quad frames; start, sizes and unreadable files."""
    rig = make_rig("separate", n=2)
    folders = [tmp_path / f"cam{k + 1} photos" for k in range(2)]
    for k, folder in enumerate(folders):
        folder.mkdir()
        (folder / "notes.txt").write_text("not an image")
        for i in range(11):
            cv2.imwrite(str(folder / f"img{i}.png"), views_for(i, 2)[k])
    src = open_video(rig, [str(f) for f in folders])
    assert src.n_frames == 11 and src.lossless and src.fps == rig.fps
    for i, views in enumerate(src):
        for v, e in zip(views, views_for(i, 2)):
            np.testing.assert_array_equal(v, e)
    views = next(iter(open_video(rig, [str(f) for f in folders], start=10)))
    np.testing.assert_array_equal(views[1], views_for(10, 2)[1])
    # quad frames as JPEG: lossy
    quad = make_rig()
    qf = tmp_path / "quad"
    qf.mkdir()
    for i in range(3):
        cv2.imwrite(str(qf / f"{i:03d}.jpg"), np.zeros((2 * TILE[1], 2 * TILE[0], 3), np.uint8))
    src = open_video(quad, str(qf))
    assert src.n_frames == 3 and not src.lossless and len(next(iter(src))) == 4
    # errors name the folder or the file
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(VideoError, match=f"^{empty}: is a folder without images"):
        open_video(rig, [str(empty), str(folders[1])])
    cv2.imwrite(str(folders[0] / "img11.png"), np.zeros((5, 5, 3), np.uint8))
    cv2.imwrite(str(folders[1] / "img11.png"), views_for(11, 2)[1])
    with pytest.raises(VideoError, match=r"img11.png: image size 5x5 differs from the folder's first image \(48x32\)"):
        list(open_video(rig, [str(f) for f in folders]))
    (folders[0] / "img11.png").write_bytes(b"garbage")
    with pytest.raises(VideoError, match=r"img11.png: cannot read as an image \(frame 11 of "):
        list(open_video(rig, [str(f) for f in folders]))
    with pytest.raises(VideoError, match="frame size 96x64 does not match camera cam1: expected 48x32"):
        open_video(rig, [str(qf), str(folders[1])])


def test_sink_atomic(tmp_path):
    rig = make_rig()
    path = str(tmp_path / "out.avi")
    sink = VideoSink(rig, path)
    sink.write(views_for(0))
    assert not os.path.exists(path)          # only a temporary file so far
    sink.close()
    assert os.path.exists(path)
    assert [p for p in os.listdir(tmp_path) if p != "out.avi"] == []
    # an exception inside the context removes the temporary file, keeps no target
    path2 = str(tmp_path / "fail.avi")
    with pytest.raises(RuntimeError):
        with VideoSink(rig, path2) as sink:
            sink.write(views_for(0))
            raise RuntimeError("boom")
    assert sorted(os.listdir(tmp_path)) == ["out.avi"]


def test_sink_bad_views(tmp_path):
    rig = make_rig()
    with VideoSink(rig, str(tmp_path / "x.avi")) as sink:
        with pytest.raises(ValueError, match=r"views: expected 4 \(one per camera"):
            sink.write(views_for(0)[:3])
        bad = views_for(0)
        bad[1] = np.zeros((10, 10, 3), np.uint8)
        with pytest.raises(ValueError, match=r"views\[1\] \(cam2\): expected \(32, 48, 3\) uint8, got \(10, 10, 3\) uint8"):
            sink.write(bad)
        sink.write(views_for(0))


def test_sink_bad_codec(tmp_path):
    rig = make_rig()
    with pytest.raises(VideoError, match=r"unknown codec 'nonsense'"):
        VideoSink(rig, str(tmp_path / "x.avi"), codec="nonsense")
    with pytest.raises(VideoError, match=r"x\.zzz: cannot write a video with codec 'ffv1'"):
        VideoSink(rig, str(tmp_path / "x.zzz"))
    assert os.listdir(tmp_path) == []


def test_sink_odd_size(tmp_path):
    rig = make_rig("separate", n=1, size=(49, 32))
    path = str(tmp_path / "odd.avi")
    with pytest.raises(VideoError) as e:
        VideoSink(rig, path)
    assert str(e.value) == f"{path}: cannot write frames of odd size 49x32 (OpenCV's FFmpeg writer would crop them to even)"
    assert os.listdir(tmp_path) == []


# ---- errors ------------------------------------------------------------------------------
def test_wrong_size(tmp_path):
    rig = make_rig()
    path = raw_video(tmp_path / "big.avi", (100, 64), 2)
    with pytest.raises(VideoError) as e:
        open_video(rig, path)
    assert str(e.value) == f"{path}: frame size 100x64 does not match the rig: expected 96x64 (2x2 tiles of 48x32)"


def test_odd_size(tmp_path):
    rig = make_rig()
    # OpenCV's writer rounds sizes down to even: make the odd video as a GIF (Pillow)
    from PIL import Image

    frames = [Image.fromarray(np.full((64, 97, 3), 40 * i, np.uint8)) for i in range(2)]
    path = str(tmp_path / "odd.gif")
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=40)
    with pytest.raises(VideoError) as e:
        open_video(rig, path)
    assert str(e.value) == (f"{path}: frame size 97x64 is odd; a quad frame holds 2x2 equal tiles: "
                            f"expected 96x64 (tiles of 48x32)")


def test_separate_wrong_size(tmp_path):
    rig = make_rig("separate", n=2)
    a = raw_video(tmp_path / "a.avi", TILE, 2)
    b = raw_video(tmp_path / "b.avi", (50, 32), 2)
    with pytest.raises(VideoError) as e:
        open_video(rig, [a, b])
    assert str(e.value) == f"{b}: frame size 50x32 does not match camera cam2: expected 48x32"


def test_missing_file(tmp_path):
    path = str(tmp_path / "nothere.avi")
    with pytest.raises(VideoError) as e:
        open_video(make_rig(), path)
    assert str(e.value) == f"{path}: file not found"


def test_not_a_video(tmp_path):
    path = tmp_path / "junk.avi"
    path.write_bytes(b"this is not a video\n" * 50)
    with pytest.raises(VideoError) as e:
        open_video(make_rig(), str(path))
    assert str(e.value) == f"{path}: cannot open as a video (unknown format or codec, or damaged)"


def test_empty_file(tmp_path):
    path = tmp_path / "empty.avi"
    path.write_bytes(b"")
    with pytest.raises(VideoError) as e:
        open_video(make_rig(), str(path))
    assert str(e.value) == f"{path}: video is empty (0 bytes)"


def test_empty_video(tmp_path):
    # a valid container with no frame in it
    rig = make_rig()
    path = str(tmp_path / "noframes.avi")
    VideoSink(rig, path).close()
    with pytest.raises(VideoError) as e:
        open_video(rig, path)
    assert str(e.value) == f"{path}: video is empty (no frames)"


def test_truncated_file(tmp_path):
    rig = make_rig()
    full = write_quad(str(tmp_path / "full.avi"), rig, 10)
    data = open(full, "rb").read()
    path = str(tmp_path / "cut.avi")
    with open(path, "wb") as fh:
        fh.write(data[: int(len(data) * 0.6)])
    src = open_video(rig, path)
    assert src.n_frames == 10                  # the header still declares 10
    seen = []
    with pytest.raises(VideoError) as e:
        for i, views in src.frames():
            seen.append(i)
            np.testing.assert_array_equal(views[0], views_for(i)[0])
    k = len(seen)
    assert 0 < k < 10
    assert str(e.value) == (f"{path}: ends early at frame {k}: last readable frame {k - 1}; "
                            f"the file header says 10 frames")


def test_start_past_end(tmp_path):
    rig = make_rig()
    path = write_quad(str(tmp_path / "q.avi"), rig, 3)
    with pytest.raises(VideoError) as e:
        open_video(rig, path, start=3)
    assert str(e.value) == f"{path}: start frame 3 is past the end (the video has 3 frames, last frame 2)"


def test_separate_unequal_length(tmp_path):
    rig = make_rig("separate", n=2)
    a = raw_video(tmp_path / "a.avi", TILE, 6)
    b = raw_video(tmp_path / "b.avi", TILE, 4)
    with pytest.raises(VideoError) as e:
        open_video(rig, [a, b])
    assert str(e.value) == f"{b}: ends early at frame 4: last readable frame 3; {a} has 6 frames"


def test_separate_unequal_length_found_while_streaming(tmp_path):
    # headers agree (b declares 6) but b's data stops early: found while reading
    rig = make_rig("separate", n=2)
    a = raw_video(tmp_path / "a.avi", TILE, 6)
    full = raw_video(tmp_path / "full.avi", TILE, 6)
    data = open(full, "rb").read()
    b = str(tmp_path / "b.avi")
    with open(b, "wb") as fh:
        fh.write(data[: int(len(data) * 0.6)])
    n = 0
    with pytest.raises(VideoError) as e:
        for _ in open_video(rig, [a, b]):
            n += 1
    assert 0 < n < 6
    assert str(e.value) == f"{b}: ends early at frame {n}: last readable frame {n - 1}; {a} has frame {n}"


def test_wrong_number_of_files(tmp_path):
    with pytest.raises(VideoError, match=r"a quad rig takes exactly one video, got 2"):
        open_video(make_rig(), ["a.avi", "b.avi"])
    with pytest.raises(VideoError, match=r"expected 3 files, got 1"):
        open_video(make_rig("separate", n=3), ["a.avi"])
