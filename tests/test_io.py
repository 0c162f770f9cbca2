"""The capture folder contract, calibration files and results: round trips and every error."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import canonical_opencv, canonical_rig

import jaxblur
from jaxblur.io import (
    CaptureError,
    load_calibration,
    load_capture,
    save_calibration,
    write_capture,
    write_result,
)

W, H = 64, 48  # small images: the contract, not the size, is under test
CAPTURE = {
    "target": {"kind": "dot", "radius_mm": 5.0, "polarity": "bright"},
    "moments": 8,
    "targets": [{"left_px": [10.0, 20.0], "right_px": [12.5, 20.0]}],
}


def _small_rig():
    c = canonical_opencv()
    return jaxblur.StereoRig.from_opencv(c["K1"], c["D1"], c["K2"], c["D2"], c["R"], c["T"], (W, H))


def _images(dtype=np.uint8):
    rng = np.random.default_rng(0)
    hi = np.iinfo(dtype).max
    return (rng.integers(0, hi, (H, W)).astype(dtype), rng.integers(0, hi, (H, W)).astype(dtype))


@pytest.fixture
def folder(tmp_path):
    left, right = _images()
    return write_capture(tmp_path / "cap", _small_rig(), left, right, CAPTURE)


def _assert_same_rig(a, b):
    for ca, cb in zip(a.cameras, b.cameras, strict=True):
        for name in ("K", "dist", "R", "t"):
            np.testing.assert_allclose(getattr(ca, name), getattr(cb, name), atol=1e-12)
    assert a.image_size == b.image_size


# ---------------------------------------------------------------------------- calibration
def test_calibration_round_trip_and_opencv_reads_it(tmp_path):
    rig = canonical_rig()
    path = tmp_path / "calibration.yaml"
    save_calibration(path, rig)
    _assert_same_rig(load_calibration(path), rig)
    # What OpenCV itself reads from our file is the stereoCalibrate convention.
    c = canonical_opencv()
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    for key in ("K1", "D1", "K2", "D2", "R", "T"):
        np.testing.assert_allclose(fs.getNode(key).mat().reshape(np.shape(c[key])), c[key])
    size = fs.getNode("image_size")
    assert [int(size.at(i).real()) for i in range(size.size())] == [1920, 1080]
    fs.release()


def test_calibration_from_opencv_written_file(tmp_path):
    # A file written by plain cv2.FileStorage (image_size as a 2×1 matrix, R as rvec).
    c = canonical_opencv()
    path = tmp_path / "calib.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key in ("K1", "D1", "K2", "D2", "T"):
        fs.write(key, np.asarray(c[key], float))
    fs.write("R", cv2.Rodrigues(c["R"])[0])
    fs.write("image_size", np.array([1920, 1080], dtype=np.int32))
    fs.release()
    _assert_same_rig(load_calibration(path), canonical_rig())


def test_calibration_json(tmp_path):
    c = canonical_opencv()
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({k: np.asarray(v).tolist() for k, v in c.items()}))
    _assert_same_rig(jaxblur.load_calibration(path), canonical_rig())


def _json_calib(tmp_path, **changes):
    data = {k: np.asarray(v).tolist() for k, v in canonical_opencv().items()}
    for k, v in changes.items():
        if v is None:
            del data[k]
        else:
            data[k] = v
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"T": None}, "missing key `T`"),
        ({"K1": None}, "missing key `K1`"),
        ({"K2": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]}, "`K2` must be 3×3"),
        ({"D1": [0.1, 0.2, 0.3]}, "`D1` must be"),
        ({"T": [1.0, 2.0]}, "`T` must be 3"),
        ({"R": np.diag([1.0, 1.0, 2.0]).tolist()}, "`R` is not a rotation"),
        (
            {"K1": [[1.0, 0.0, 0.0], [0.0, "x", 0.0], [0.0, 0.0, 1.0]]},
            "`K1` is not a numeric matrix",
        ),
        ({"image_size": [1920]}, "`image_size` must be 2"),
        ({"image_size": [1920, -5]}, "`image_size` must be two positive"),
        ({"D2": [0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0]}, "`D2` has 8 coefficients"),
    ],
)
def test_calibration_errors_name_file_and_key(tmp_path, changes, match):
    path = _json_calib(tmp_path, **changes)
    with pytest.raises(CaptureError, match=match) as e:
        load_calibration(path)
    assert str(path) in str(e.value)


def test_calibration_non_finite_in_yaml(tmp_path):
    path = tmp_path / "calibration.yaml"
    save_calibration(path, canonical_rig())
    text = path.read_text()
    # Put a NaN into K2's data, as a corrupted or hand-edited file might hold.
    i = text.index("K2:")
    j = text.index("data: [", i) + len("data: [")
    path.write_text(text[:j] + " .nan," + text[text.index(",", j) + 1 :])
    with pytest.raises(CaptureError, match=r"calibration.yaml: key `K2` has a non-finite"):
        load_calibration(path)


def test_calibration_missing_and_malformed_files(tmp_path):
    with pytest.raises(CaptureError, match="nope.yaml: calibration file not found"):
        load_calibration(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\nK1: [1, 2\n  bad: : :\n")
    with pytest.raises(CaptureError, match="bad.yaml"):
        load_calibration(bad)
    badj = tmp_path / "bad.json"
    badj.write_text("{not json")
    with pytest.raises(CaptureError, match="bad.json: not valid JSON"):
        load_calibration(badj)


# ---------------------------------------------------------------------------- capture folder
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_capture_round_trip(tmp_path, dtype):
    left, right = _images(dtype)
    write_capture(tmp_path, _small_rig(), left, right, CAPTURE)
    cap = jaxblur.load_capture(tmp_path)
    assert cap.bit_depth == (8 if dtype == np.uint8 else 16)
    assert cap.left.dtype == np.float64 and cap.left.shape == (H, W)
    np.testing.assert_array_equal(cap.left, left)
    np.testing.assert_array_equal(cap.right, right)
    assert (cap.radius_mm, cap.polarity, cap.moments) == (5.0, "bright", 8)
    assert cap.hints == [((10.0, 20.0), (12.5, 20.0))]
    assert cap.folder == tmp_path and cap.image_size == (W, H)
    _assert_same_rig(cap.rig, _small_rig())


def test_capture_defaults(folder):
    (folder / "capture.json").write_text(
        json.dumps({"target": {"kind": "dot", "radius_mm": 2, "polarity": "dark"}})
    )
    cap = load_capture(folder)
    assert cap.moments == 16 and cap.hints is None and cap.polarity == "dark"


@pytest.mark.parametrize(
    "content, match",
    [
        ({"moments": 16}, "`target`"),
        ({"target": {"kind": "ring", "radius_mm": 5, "polarity": "bright"}}, "`target.kind`"),
        ({"target": {"kind": "dot", "radius_mm": 0, "polarity": "bright"}}, "`target.radius_mm`"),
        ({"target": {"kind": "dot", "radius_mm": "5", "polarity": "bright"}}, "`target.radius_mm`"),
        ({"target": {"kind": "dot", "radius_mm": 5}}, "`target.polarity`"),
        ({"target": {"kind": "dot", "radius_mm": 5, "polarity": "grey"}}, "`target.polarity`"),
        ({**CAPTURE, "moments": 0}, "`moments`"),
        ({**CAPTURE, "moments": 16.0}, "`moments`"),
        ({**CAPTURE, "targets": {"left_px": [1, 2]}}, "`targets` must be a list"),
        ({**CAPTURE, "targets": [{"left_px": [1, 2]}]}, r"`targets\[0\].right_px`"),
        ({**CAPTURE, "targets": [{"left_px": [1, 2], "right_px": [1e4, 2]}]}, "outside"),
        ([1, 2], "JSON object"),
    ],
)
def test_capture_json_errors(folder, content, match):
    (folder / "capture.json").write_text(json.dumps(content))
    with pytest.raises(CaptureError, match=match) as e:
        load_capture(folder)
    assert "capture.json" in str(e.value)


def test_capture_file_errors(folder, tmp_path):
    with pytest.raises(CaptureError, match="capture folder not found"):
        load_capture(tmp_path / "absent")
    (folder / "capture.json").write_text("{")
    with pytest.raises(CaptureError, match="capture.json: not valid JSON"):
        load_capture(folder)
    (folder / "capture.json").unlink()
    with pytest.raises(CaptureError, match="capture.json: not found"):
        load_capture(folder)
    (folder / "capture.json").write_text(json.dumps(CAPTURE))
    (folder / "right.png").unlink()
    with pytest.raises(CaptureError, match="right.png: image not found"):
        load_capture(folder)
    (folder / "calibration.yaml").unlink()
    with pytest.raises(CaptureError, match="calibration.yaml: calibration file not found"):
        load_capture(folder)


def test_capture_image_errors(folder):
    left, _ = _images()
    rgb = np.stack([left, left // 2, left], axis=-1)
    cv2.imwrite(str(folder / "left.png"), rgb)
    with pytest.raises(CaptureError, match="left.png: must be grayscale"):
        load_capture(folder)
    # Gray stored as three identical channels carries nothing invented: accepted.
    cv2.imwrite(str(folder / "left.png"), np.stack([left] * 3, axis=-1))
    np.testing.assert_array_equal(load_capture(folder).left, left)
    cv2.imwrite(str(folder / "left.png"), left[:-2])
    with pytest.raises(CaptureError, match="left.png .* and right.png .* differ"):
        load_capture(folder)
    (folder / "left.png").write_bytes(b"not a png")
    with pytest.raises(CaptureError, match="left.png: not a readable image"):
        load_capture(folder)


def test_capture_image_size_disagreement_names_both(folder):
    save_calibration(folder / "calibration.yaml", canonical_rig())  # 1920×1080
    with pytest.raises(
        CaptureError, match=r"calibration.yaml: key `image_size` \[1920, 1080\].*64×48"
    ):
        load_capture(folder)


def test_write_capture_refuses_bad_images(tmp_path):
    left, right = _images()
    rig = _small_rig()
    with pytest.raises(ValueError, match="`left` must be uint8 or uint16"):
        write_capture(tmp_path, rig, left.astype(float), right, CAPTURE)
    with pytest.raises(ValueError, match="`right` must be a"):
        write_capture(tmp_path, rig, left, right[..., None], CAPTURE)
    with pytest.raises(ValueError, match="image_size"):
        write_capture(tmp_path, canonical_rig(), left, right, CAPTURE)
    with pytest.raises(CaptureError, match="`target.polarity`"):
        write_capture(tmp_path, rig, left, right, {"target": {"kind": "dot", "radius_mm": 1}})
    assert not any(tmp_path.iterdir()), "nothing is written for an invalid capture"


# ---------------------------------------------------------------------------- results
def test_write_result_atomic_and_plain_json(tmp_path):
    path = tmp_path / "out" / "result.json"
    result = {
        "moments": np.int64(2),
        "targets": [{"D_mm": np.array([1.0, 2.0, 3.0]), "converged": np.bool_(True), "x": np.nan}],
    }
    write_result(path, result)
    assert json.loads(path.read_text()) == {
        "moments": 2,
        "targets": [{"D_mm": [1.0, 2.0, 3.0], "converged": True, "x": None}],
    }
    write_result(path, {"moments": 3})  # replaces; no temporary file left behind
    assert json.loads(path.read_text()) == {"moments": 3}
    assert [p.name for p in path.parent.iterdir()] == ["result.json"]
    with pytest.raises(TypeError):
        write_result(path, {"bad": object()})
    assert json.loads(path.read_text()) == {"moments": 3}, "a failed write leaves the old file"
    assert [p.name for p in path.parent.iterdir()] == ["result.json"]


# ---------------------------------------------------------------------------- rig layouts
def _write_fs(path, entries: dict) -> None:
    """Write `entries` with cv2.FileStorage (YAML, XML or JSON as the suffix says)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in entries.items():
        fs.write(key, np.asarray(value, dtype=float))
    fs.release()


def _stereo_calib_layout(folder, c=None):
    """OpenCV's stereo_calib sample's files: intrinsics.yml (M1 D1 M2 D2) and extrinsics.yml
    (R T R1 R2 P1 P2 Q), without image_size, as cv2.stereoCalibrate and stereoRectify give."""
    c = canonical_opencv() if c is None else c
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        c["K1"], c["D1"], c["K2"], c["D2"], (W, H), c["R"], np.reshape(c["T"], (3, 1))
    )
    _write_fs(
        folder / "intrinsics.yml", {"M1": c["K1"], "D1": c["D1"], "M2": c["K2"], "D2": c["D2"]}
    )
    _write_fs(
        folder / "extrinsics.yml",
        {"R": c["R"], "T": c["T"], "R1": R1, "R2": R2, "P1": P1, "P2": P2, "Q": Q},
    )
    return [folder / "intrinsics.yml", folder / "extrinsics.yml"]


def _rig_capture(folder, left, right, ext, **keys):
    """A capture folder in a rig's layout: images under cam0/ cam1/, stereo_calib's files."""
    names = {"left": f"cam0/frame_000123.{ext}", "right": f"cam1/frame_000123.{ext}"}
    for side, img in (("left", left), ("right", right)):
        (folder / names[side]).parent.mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(folder / names[side]), img)
    _stereo_calib_layout(folder)
    content = {
        **CAPTURE,
        "images": names,
        "calibration": ["intrinsics.yml", "extrinsics.yml"],
        **keys,
    }
    (folder / "capture.json").write_text(json.dumps(content))
    return folder


@pytest.mark.parametrize("ext, dtype", [("tiff", np.uint16), ("bmp", np.uint8)])
def test_named_files_in_subfolders(tmp_path, ext, dtype):
    left, right = _images(dtype)
    cap = load_capture(_rig_capture(tmp_path, left, right, ext))
    assert cap.image_paths == (
        tmp_path / f"cam0/frame_000123.{ext}",
        tmp_path / f"cam1/frame_000123.{ext}",
    )
    assert cap.calibration_paths == (tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml")
    np.testing.assert_array_equal(cap.left, left)
    np.testing.assert_array_equal(cap.right, right)
    assert cap.bit_depth == (16 if dtype == np.uint16 else 8)
    assert cap.saturation == np.iinfo(dtype).max
    _assert_same_rig(cap.rig, _small_rig())  # image_size taken from the images


def test_stereo_calib_layout_read_together(tmp_path):
    paths = _stereo_calib_layout(tmp_path)
    rig = load_calibration(paths)
    assert rig.image_size is None, "no image_size in the files: none invented"
    _assert_same_rig(jaxblur.StereoRig(rig.left, rig.right, (W, H)), _small_rig())
    with pytest.raises(CaptureError, match=r"intrinsics.yml: missing key `R`"):
        load_calibration(paths[:1])


def test_calibration_keys_given_twice(tmp_path):
    paths = _stereo_calib_layout(tmp_path)
    c = canonical_opencv()
    # The same value twice (M1 in one file, K1 in another) is one key.
    _write_fs(tmp_path / "again.yml", {"K1": c["K1"]})
    load_calibration([*paths, tmp_path / "again.yml"])
    K = c["K1"].copy()
    K[0, 0] += 1.0
    _write_fs(tmp_path / "other.yml", {"K1": K})
    with pytest.raises(CaptureError, match=r"intrinsics.yml: key `M1` and .*other.yml: key `K1`"):
        load_calibration([*paths, tmp_path / "other.yml"])
    _write_fs(tmp_path / "both.yml", {**{k: c[k] for k in "RT"}, "K1": c["K1"], "M1": K})
    with pytest.raises(CaptureError, match=r"both.yml: key `K1` and .*both.yml: key `M1`"):
        load_calibration([tmp_path / "both.yml", paths[0]])


@pytest.mark.parametrize("suffix", ["yml", "xml", "json"])
def test_calibration_filestorage_formats(tmp_path, suffix):
    c = canonical_opencv()
    aliases = {"cameraMatrix1": c["K1"], "distCoeffs1": c["D1"], "cameraMatrix2": c["K2"]}
    _write_fs(
        tmp_path / f"calib.{suffix}", {**aliases, "distCoeffs2": c["D2"], "R": c["R"], "T": c["T"]}
    )
    rig = load_calibration(tmp_path / f"calib.{suffix}")
    _assert_same_rig(jaxblur.StereoRig(rig.left, rig.right, (W, H)), _small_rig())


def test_json_calibration_through_load_capture(folder):
    c = canonical_opencv()
    data = {k: np.asarray(v).tolist() for k, v in c.items() if k != "image_size"}
    (folder / "calib.json").write_text(json.dumps(data))
    (folder / "calibration.yaml").unlink()
    (folder / "capture.json").write_text(json.dumps({**CAPTURE, "calibration": "calib.json"}))
    cap = load_capture(folder)
    assert cap.calibration_paths == (folder / "calib.json",)
    _assert_same_rig(cap.rig, _small_rig())
    # Plain JSON that OpenCV's parser refuses (NaN) is read as JSON, and its entry refused.
    data["T"][0] = float("nan")
    (folder / "calib.json").write_text(json.dumps(data))
    with pytest.raises(CaptureError, match=r"calib.json: key `T` has a non-finite entry"):
        load_capture(folder)


def test_metres_translation_rejected(tmp_path):
    c = canonical_opencv()
    path = _json_calib(tmp_path, T=(np.asarray(c["T"]) / 1000.0).tolist())
    with pytest.raises(CaptureError, match=r"key `T` = .* looks like metres.*millimetres") as e:
        load_calibration(path)
    assert str(path) in str(e.value)


def _colour(dtype=np.uint16):
    rng = np.random.default_rng(1)
    hi = 4000 if dtype == np.uint16 else 250
    return rng.integers(0, hi, (H, W, 3)).astype(dtype)  # B, G, R as cv2 writes them


def test_colour_channels(tmp_path):
    left, right = _colour(), _colour()[::-1].copy()
    folder = _rig_capture(tmp_path, left, right, "tiff")
    with pytest.raises(CaptureError, match=r"frame_000123.tiff: must be grayscale.*\"channel\""):
        load_capture(folder)
    folder = _rig_capture(tmp_path, left, right, "tiff", channel="red")
    cap = load_capture(folder)
    np.testing.assert_array_equal(cap.left, left[..., 2])
    np.testing.assert_array_equal(cap.right, right[..., 2])
    assert cap.channel == "red"
    cap = load_capture(folder, channel="gray")  # the keyword overrides capture.json
    lum = left.astype(float) @ [0.114, 0.587, 0.299]
    np.testing.assert_allclose(cap.left, lum, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cap.left, cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), atol=0.6)
    np.testing.assert_array_equal(load_capture(folder, channel="blue").left, left[..., 0])
    np.testing.assert_array_equal(load_capture(folder, channel="green").left, left[..., 1])


def test_gray_luminance_keeps_clipped_pixels_masked(tmp_path):
    left = _colour(np.uint8)
    left[5, 7, 2] = 255  # red clipped: the luminance is unknown
    folder = _rig_capture(tmp_path, left, left, "png", channel="gray")
    cap = load_capture(folder)
    assert cap.left[5, 7] == cap.saturation == 255
    assert np.count_nonzero(cap.left >= 255) == 1


def _twelve_bit(shift=0):
    """A 12-bit camera's image in a 16-bit file: noisy background, a dot clipped at 4095."""
    rng = np.random.default_rng(2)
    v, u = np.mgrid[0:H, 0:W]
    r = np.hypot(u - 30.0 - shift, v - 24.0)
    img = 300.0 + 8000.0 * np.clip(7.0 - r, 0.0, 1.0) + rng.normal(0.0, 10.0, (H, W))
    return np.clip(np.rint(img), 0, 4095).astype(np.uint16)


def test_twelve_bit_saturation(tmp_path):
    from jaxblur.detect import detect_blobs

    left, right = _twelve_bit(), _twelve_bit(2.5)
    assert np.count_nonzero(left == 4095) >= 20
    folder = _rig_capture(tmp_path, left, right, "tiff", saturation=4095)
    cap = load_capture(folder)
    assert (cap.bit_depth, cap.saturation) == (16, 4095.0)
    (blob,) = detect_blobs(cap.left, "bright", bit_depth=cap.bit_depth, saturation=cap.saturation)
    assert blob.saturated
    (blob,) = detect_blobs(cap.left, "bright", bit_depth=cap.bit_depth)
    assert not blob.saturated, "at 65535 the clip is not seen"
    assert load_capture(folder, saturation=4000).saturation == 4000.0
    # Without "saturation": masked at the container's maximum, with a warning naming the file.
    with pytest.warns(UserWarning) as record:
        cap = load_capture(_no_saturation(folder))
    assert cap.saturation == 65535.0
    messages = [str(w.message) for w in record]
    assert len(messages) == 2
    for side, m in zip(("cam0", "cam1"), messages, strict=True):
        assert f"{side}/frame_000123.tiff" in m and "4095" in m and '"saturation"' in m


def _no_saturation(folder):
    content = json.loads((folder / "capture.json").read_text())
    content.pop("saturation", None)
    (folder / "capture.json").write_text(json.dumps(content))
    return folder


def test_jpeg_warns(folder):
    left, _ = _images()
    cv2.imwrite(str(folder / "left.jpg"), left)
    (folder / "capture.json").write_text(json.dumps({**CAPTURE, "images": {"left": "left.jpg"}}))
    with pytest.warns(UserWarning, match=r"left.jpg: JPEG's lossy compression biases the fit"):
        cap = load_capture(folder)
    assert cap.image_paths == (folder / "left.jpg", folder / "right.png")


def test_other_bit_depths_refused(folder):
    left, _ = _images()
    cv2.imwrite(str(folder / "left.tiff"), left.astype(np.float32))
    (folder / "capture.json").write_text(json.dumps({**CAPTURE, "images": {"left": "left.tiff"}}))
    with pytest.raises(CaptureError, match=r"left.tiff: must be 8- or 16-bit .*float32"):
        load_capture(folder)


def test_overrides_relative_to_the_current_directory(folder, tmp_path, monkeypatch):
    left, right = _images()
    (tmp_path / "elsewhere").mkdir()
    cv2.imwrite(str(tmp_path / "elsewhere" / "l.png"), right)
    save_calibration(tmp_path / "elsewhere" / "c.yaml", _small_rig())
    monkeypatch.chdir(tmp_path)
    cap = load_capture(folder, left="elsewhere/l.png", calibration="elsewhere/c.yaml")
    assert cap.image_paths == (Path("elsewhere/l.png"), folder / "right.png")
    assert cap.calibration_paths == (Path("elsewhere/c.yaml"),)
    np.testing.assert_array_equal(cap.left, right)
    cap = load_capture(folder, right="elsewhere/l.png", calibration=["elsewhere/c.yaml"])
    np.testing.assert_array_equal(cap.right, right)
    with pytest.raises(CaptureError, match="the `channel` override must be one of"):
        load_capture(folder, channel="grey")
    with pytest.raises(CaptureError, match="the `saturation` override must be a number > 0"):
        load_capture(folder, saturation=-1)
    with pytest.raises(CaptureError, match=r"the `saturation` override = 300 exceeds .* 255"):
        load_capture(folder, saturation=300)
    with pytest.raises(CaptureError, match=r"elsewhere/nope.png: image not found"):
        load_capture(folder, left="elsewhere/nope.png")


@pytest.mark.parametrize(
    "keys, match",
    [
        ({"images": "left.tiff"}, "key `images` must be an object"),
        ({"images": {"Left": "left.png"}}, r"key `images.Left` is not one of `images.left`"),
        ({"images": {"left": 3}}, "key `images.left` must be a file name"),
        ({"images": {"right": ""}}, "key `images.right` must be a file name"),
        ({"calibration": 3}, "key `calibration` must be a file name or a list"),
        ({"calibration": []}, r"key `calibration` must be .* \(read together, not empty\), got"),
        ({"calibration": ["a.yml", None]}, r"key `calibration\[1\]` must be a file name"),
        ({"channel": "grey"}, "key `channel` must be one of"),
        ({"channel": 1}, "key `channel` must be one of"),
        ({"saturation": "4095"}, "key `saturation` must be a number > 0"),
        ({"saturation": 0}, "key `saturation` must be a number > 0"),
        ({"saturation": True}, "key `saturation` must be a number > 0"),
        ({"saturation": 4095}, r"key `saturation` = 4095 exceeds the 8-bit images' maximum 255"),
    ],
)
def test_capture_json_new_key_errors(folder, keys, match):
    (folder / "capture.json").write_text(json.dumps({**CAPTURE, **keys}))
    with pytest.raises(CaptureError, match=match) as e:
        load_capture(folder)
    assert "capture.json" in str(e.value)


def test_named_files_missing(folder):
    for keys, match in (
        ({"images": {"right": "cam1/x.tiff"}}, r"cam1/x.tiff: image not found"),
        (
            {"calibration": ["calibration.yaml", "extra.yml"]},
            "extra.yml: calibration file not found",
        ),
    ):
        (folder / "capture.json").write_text(json.dumps({**CAPTURE, **keys}))
        with pytest.raises(CaptureError, match=match):
            load_capture(folder)


def test_write_capture_writes_the_default_layout(tmp_path):
    left, right = _images()
    for keys in ({"images": {"left": "a.png"}}, {"calibration": "c.yml"}):
        with pytest.raises(ValueError, match="write_capture writes"):
            write_capture(tmp_path, _small_rig(), left, right, {**CAPTURE, **keys})
    assert not any(tmp_path.iterdir())
    named = {"images": {"left": "left.png", "right": "right.png"}, "saturation": 250}
    write_capture(tmp_path, _small_rig(), left, right, {**CAPTURE, **named})
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "calibration.yaml",
        "capture.json",
        "left.png",
        "right.png",
    ]
    assert load_capture(tmp_path).saturation == 250.0
