"""Files at the edges: the capture folder (input contract), calibrations, results.

The capture folder (docs/formats.md)::

    CAPTURE/
      calibration.yaml   K1, D1, K2, D2, R, T[, image_size [w, h]] (OpenCV FileStorage
                         YAML/XML/JSON or plain JSON; OpenCV's other names, M1, D1, M2, D2, ...)
      left.png, right.png   8- or 16-bit, gray or colour, any format OpenCV reads
      capture.json       {"target": {"kind": "dot", "radius_mm": 5.0, "polarity": "bright"},
                          "moments": 16, "targets": [{"left_px": [u, v], "right_px": [u, v]}],
                          "images": {"left": "...", "right": "..."}, "calibration": "..." | [...],
                          "channel": "gray"|"red"|"green"|"blue", "saturation": 4095}

Everything read is validated here, once, so that the numerical code never sees a malformed
input: each problem raises `CaptureError` (a `ValueError`) naming the file and the key.

A colour image is read through the channel capture.json names: one of its channels as
recorded, or the luminance; without a channel it is an error (a weighted conversion invents
levels, and rescales the noise, that the sensor never recorded, so it is the user's choice),
except that a 3-channel file whose channels are all identical (a gray image saved as RGB by
some tool) carries no invented information and is accepted.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import numbers
import os
import re
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from jaxtyping import Float

from .formats import problem, value_problem

if TYPE_CHECKING:  # pragma: no cover
    from .camera import StereoRig

__all__ = [
    "Capture",
    "CaptureError",
    "load_calibration",
    "save_calibration",
    "load_capture",
    "is_sequence",
    "load_sequence",
    "SequenceCapture",
    "SequenceSpec",
    "FrameError",
    "write_capture",
    "write_result",
    "write_csv",
    "check_output_path",
]

_CALIB_KEYS = ("K1", "D1", "K2", "D2", "R", "T", "image_size")
# The names OpenCV's samples (stereo_calib: M1 D1 M2 D2 in intrinsics.yml, R T in
# extrinsics.yml) and users of cv2.stereoCalibrate write each key under.
_ALIASES: dict[str, tuple[str, ...]] = {
    "K1": ("K1", "M1", "cameraMatrix1", "cameraMatrixL"),
    "D1": ("D1", "distCoeffs1", "distortionCoefficients1", "distCoeffsL"),
    "K2": ("K2", "M2", "cameraMatrix2", "cameraMatrixR"),
    "D2": ("D2", "distCoeffs2", "distortionCoefficients2", "distCoeffsR"),
    "R": ("R",),
    "T": ("T",),
    "image_size": ("image_size", "imageSize"),
}
# Below this norm (mm) T is a stereo baseline in metres: a rig's ≥ 0.1 m is ≥ 100 in mm.
_METRES_T_NORM = 5.0


class CaptureError(ValueError):
    """A capture folder, calibration or result file that breaks the contract of docs/formats.md."""


def _found(x: Any, limit: int = 80) -> str:
    """A short repr of a value found where something else was expected."""
    if isinstance(x, np.ndarray):
        x = x.tolist()
    s = repr(x)
    return s if len(s) <= limit else s[: limit - 1] + "…"


# ---------------------------------------------------------------------------- calibration
def _node_value(node) -> Any:
    """A FileStorage node as plain values: an opencv-matrix as an array, sequences as lists."""
    if node.isMap():
        try:
            m = node.mat()
        except cv2.error:
            m = None
        if m is not None:
            return np.asarray(m)
        return {k: _node_value(node.getNode(k)) for k in node.keys()}
    if node.isSeq():
        return [_node_value(node.at(i)) for i in range(node.size())]
    if node.isInt() or node.isReal():
        return node.real()
    if node.isString():
        return node.string()
    return None


def _read_filestorage(path: Path) -> tuple[dict[str, Any] | None, str]:
    """(the top-level keys of an OpenCV FileStorage file, ""), or (None, why OpenCV could not
    read it)."""
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:
        # OpenCV raises cv2.error chained into a SystemError on a syntax error.
        cause = e.__cause__ if e.__cause__ is not None else e
        return None, str(cause).strip()
    try:
        if not fs.isOpened():
            return None, "OpenCV FileStorage could not open it"
        root = fs.root()
        if not root.isMap():
            return None, "its top level is not a map of keys"
        return {k: _node_value(fs.getNode(k)) for k in root.keys()}, ""
    finally:
        fs.release()


def _opencv_matrix_json(path: Path, key: str, v: Any) -> Any:
    """An OpenCV-JSON matrix ({"type_id": "opencv-matrix", rows, cols, data}) as an array."""
    if not (isinstance(v, dict) and v.get("type_id") == "opencv-matrix"):
        return v
    rows, cols, data = v.get("rows"), v.get("cols"), v.get("data")
    try:
        return np.asarray(data, dtype=np.float64).reshape(int(rows), int(cols))
    except (TypeError, ValueError) as e:
        raise CaptureError(
            f"{path}: key `{key}` is a malformed opencv-matrix (rows {rows!r}, cols {cols!r}, "
            f"data {_found(data)})"
        ) from e


def _read_calibration_file(path: Path) -> dict[str, Any]:
    """Every top-level key of one calibration file.

    One rule for every format: OpenCV FileStorage first (YAML, XML, JSON, as cv2.FileStorage
    writes them); a ``.json`` file that FileStorage cannot read is read as plain JSON.
    """
    if not path.is_file():
        raise CaptureError(f"{path}: calibration file not found")
    data, why = _read_filestorage(path)
    if data:
        return data
    if path.suffix.lower() != ".json":
        raise CaptureError(
            f"{path}: not a readable OpenCV FileStorage file ({why or 'it holds no keys'})"
        )
    try:
        plain = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CaptureError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(plain, dict):
        raise CaptureError(
            f"{path}: must hold a JSON object with keys {', '.join(_CALIB_KEYS)}, "
            f"got {type(plain).__name__}"
        )
    return {k: _opencv_matrix_json(path, k, v) for k, v in plain.items()}


def _same_value(a: Any, b: Any) -> bool:
    try:
        fa = np.asarray(a, dtype=np.float64).ravel()
        fb = np.asarray(b, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        return _found(a, 10**6) == _found(b, 10**6)
    return bool(np.array_equal(fa, fb, equal_nan=True))


@dataclass(frozen=True)
class _Entry:
    """One calibration key as found: its value, the file and the name it was given there."""

    value: Any
    path: Path
    name: str

    @property
    def where(self) -> str:
        return f"{self.path}: key `{self.name}`"


def _merged_calibration(paths: Sequence[Path]) -> dict[str, _Entry]:
    """The calibration keys of one or more files read together, under their canonical names.

    A key found twice (under two aliases in one file, or in two files) must have the same
    value each time.
    """
    merged: dict[str, _Entry] = {}
    for path in paths:
        data = _read_calibration_file(path)
        for key, names in _ALIASES.items():
            for name in names:
                if name not in data or data[name] is None:
                    continue
                new = _Entry(data[name], path, name)
                old = merged.get(key)
                if old is None:
                    merged[key] = new
                elif not _same_value(old.value, new.value):
                    raise CaptureError(
                        f"{old.where} and {new.where} disagree ({_found(old.value)} against "
                        f"{_found(new.value)}): the key is given twice with different values"
                    )
    return merged


def _missing(paths: Sequence[Path], key: str) -> CaptureError:
    files = ", ".join(str(p) for p in paths)
    names = _ALIASES[key]
    also = f" (read under any of {', '.join(names)})" if len(names) > 1 else ""
    return CaptureError(f"{files}: missing key `{key}`{also}")


def _matrix(entry: _Entry, shapes: tuple[tuple[int, ...], ...]) -> np.ndarray:
    """entry's value as a finite float64 array of one of `shapes` (flattened when 1-D is asked)."""
    try:
        a = np.asarray(entry.value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise CaptureError(
            f"{entry.where} is not a numeric matrix, got {_found(entry.value)}"
        ) from e
    for shape in shapes:
        if len(shape) == 1 and a.size == shape[0] and (a.ndim == 1 or 1 in a.shape):
            a = a.reshape(shape)
            break
        if a.shape == shape:
            break
    else:
        want = " or ".join("×".join(map(str, s)) for s in shapes)
        raise CaptureError(f"{entry.where} must be {want}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise CaptureError(f"{entry.where} has a non-finite entry: {a.tolist()}")
    return a


def _check_K(entry: _Entry, K: np.ndarray) -> None:
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CaptureError(f"{entry.where} must have positive fx, fy, got {K[0, 0]}, {K[1, 1]}")
    if K[1, 0] != 0 or np.any(K[2] != (0.0, 0.0, 1.0)):
        raise CaptureError(
            f"{entry.where} must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}"
        )


def _dist(entry: _Entry) -> np.ndarray:
    d = _matrix(entry, ((4,), (5,), (8,), (12,), (14,)))
    if d.size > 5 and np.any(d[5:] != 0):
        # The rational, thin-prism and tilt terms are not modelled: refuse rather than drop.
        raise CaptureError(
            f"{entry.where} has {d.size} coefficients with non-zero terms beyond k3 "
            f"({d[5:].tolist()}); jaxblur models (k1, k2, p1, p2, k3) only"
        )
    return d[:5]


def _calibration_paths(path: str | os.PathLike | Sequence[str | os.PathLike]) -> tuple[Path, ...]:
    if isinstance(path, (str, os.PathLike)):
        return (Path(path),)
    paths = tuple(Path(p) for p in path)
    if not paths:
        raise CaptureError("no calibration file given (an empty list)")
    return paths


def _read_calibration(
    path: str | os.PathLike | Sequence[str | os.PathLike],
) -> tuple[StereoRig, Path | None]:
    """The rig of the calibration file(s), and the file its image_size came from (None: the
    calibration gives none, and the rig has no image_size)."""
    paths = _calibration_paths(path)
    data = _merged_calibration(paths)

    def entry(key: str) -> _Entry:
        if key not in data:
            raise _missing(paths, key)
        return data[key]

    K1 = _matrix(entry("K1"), ((3, 3),))
    K2 = _matrix(entry("K2"), ((3, 3),))
    _check_K(entry("K1"), K1)
    _check_K(entry("K2"), K2)
    D1 = _dist(entry("D1"))
    D2 = _dist(entry("D2"))
    R = _matrix(entry("R"), ((3, 3), (3,)))
    if R.shape == (3, 3):
        err = np.abs(R.T @ R - np.eye(3)).max()
        if err > 1e-6 or np.linalg.det(R) < 0:
            raise CaptureError(
                f"{entry('R').where} is not a rotation matrix (|RᵀR − I| = {err:.2g}, "
                f"det = {np.linalg.det(R):.6g})"
            )
    T = _matrix(entry("T"), ((3,),))
    norm = float(np.linalg.norm(T))
    if norm < _METRES_T_NORM:
        raise CaptureError(
            f"{entry('T').where} = {T.tolist()} (norm {norm:.3g}) looks like metres: the "
            f"calibration must be in millimetres (T of norm {1000 * norm:.4g}); calibrate with "
            "the board's square size in mm, or multiply T by 1000"
        )
    size, size_path = None, None
    if "image_size" in data:
        e = data["image_size"]
        s = _matrix(e, ((2,),))
        if np.any(s <= 0) or np.any(s != np.round(s)):
            raise CaptureError(f"{e.where} must be two positive integers [w, h], got {s.tolist()}")
        size, size_path = (int(s[0]), int(s[1])), e.path
    from .camera import StereoRig  # JAX: `jaxblur export` reads results without it

    return StereoRig.from_opencv(K1, D1, K2, D2, R, T, size), size_path


def load_calibration(path: str | os.PathLike | Sequence[str | os.PathLike]) -> StereoRig:
    """The `StereoRig` of a stereo calibration: one file, or several read together.

    Each file is OpenCV FileStorage (YAML, XML or JSON, as ``cv2.FileStorage`` writes it) or,
    for a ``.json`` file FileStorage cannot read, a plain JSON object of nested lists. Keys
    K1, D1, K2, D2, R, T and optionally image_size [w, h], as ``cv2.stereoCalibrate``
    returns them (X_right = R · X_left + T, T in mm; the world frame is the left camera's),
    also under OpenCV's other names (M1, cameraMatrix1, distCoeffs1, ...); other keys are
    ignored. R may be a 3×3 matrix or a Rodrigues vector. Without image_size the rig has
    none. Several files are merged key by key; a key given twice must have the same value.

    Raises `CaptureError` naming the file and key for a missing file or key, a matrix of the
    wrong shape, a non-finite entry, an R that is not a rotation, a T shorter than 5 (a
    baseline in metres) or a key given twice with different values.
    """
    return _read_calibration(path)[0]


def save_calibration(path: str | os.PathLike, rig: StereoRig) -> None:
    """Write `rig` as the capture folder's calibration.yaml (OpenCV FileStorage YAML).

    The inverse of `load_calibration`; ``cv2.FileStorage`` reads it back as K1, D1 (1×5),
    K2, D2, R (3×3), T (3×1) and image_size [w, h]. The rig needs an image_size.
    """
    path = Path(path)
    if rig.image_size is None:
        raise CaptureError(f"{path}: the rig has no image_size to write")
    R, T = rig.relative_pose()
    K1, D1 = np.asarray(rig.left.K, float), np.asarray(rig.left.dist, float)
    K2, D2 = np.asarray(rig.right.K, float), np.asarray(rig.right.dist, float)
    for key, a in (("K1", K1), ("D1", D1), ("K2", K2), ("D2", D2), ("R", R), ("T", T)):
        if not np.all(np.isfinite(a)):
            raise CaptureError(f"{path}: `{key}` of the rig has a non-finite entry")
    path.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise CaptureError(f"{path}: cannot open for writing")
    try:
        fs.write("K1", K1)
        fs.write("D1", D1.reshape(1, 5))
        fs.write("K2", K2)
        fs.write("D2", D2.reshape(1, 5))
        fs.write("R", R)
        fs.write("T", T.reshape(3, 1))
        # A plain YAML sequence, as docs/formats.md writes it, not a 2×1 opencv-matrix.
        fs.startWriteStruct("image_size", cv2.FileNode_SEQ | cv2.FileNode_FLOW)
        fs.write("", int(rig.image_size[0]))
        fs.write("", int(rig.image_size[1]))
        fs.endWriteStruct()
    finally:
        fs.release()


# ---------------------------------------------------------------------------- capture folder
_BGR_INDEX = {"blue": 0, "green": 1, "red": 2}  # cv2.imread gives colour as B, G, R
_GRAY_WEIGHTS = np.array([0.114, 0.587, 0.299])  # B, G, R: OpenCV's COLOR_BGR2GRAY
_PLATEAU_MIN_PIXELS = 20
_DEFAULT_FILES = {"calibration": "calibration.yaml", "left": "left.png", "right": "right.png"}


@dataclass(frozen=True, eq=False)
class Capture:
    """One validated capture folder.

    `left` and `right` are float64 (H, W) gray levels in the file's units (0..255 or
    0..65535; one channel, or the luminance, of a colour file as `channel` says);
    `bit_depth` is the files' (8 or 16) and `saturation` the level at and above which a
    pixel is clipped (the container's maximum unless capture.json says otherwise).
    `image_paths` are the (left, right) files read and `calibration_paths` the calibration
    files; `channel` is the channel setting (None when none was given). `hints` is a list of
    ((u, v) left, (u, v) right) pixel pairs, or None when the capture gives none (then every
    dot seen in both images is to be found).
    """

    folder: Path
    rig: StereoRig
    left: Float[np.ndarray, "H W"]
    right: Float[np.ndarray, "H W"]
    bit_depth: int
    saturation: float
    image_paths: tuple[Path, Path]
    calibration_paths: tuple[Path, ...]
    channel: str | None
    radius_mm: float
    polarity: str
    moments: int
    hints: list[tuple[tuple[float, float], tuple[float, float]]] | None
    # Each hint's "id" (its index where it gives none); None without hints.
    hint_ids: list[str | int | float] | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return (self.left.shape[1], self.left.shape[0])


def _is_jpeg(path: Path) -> bool:
    with open(path, "rb") as f:
        return f.read(3) == b"\xff\xd8\xff"


def _read_raw(path: Path) -> np.ndarray:
    """The file's samples as stored: uint8 or uint16, (H, W) or (H, W, 3) in BGR order."""
    if not path.is_file():
        raise CaptureError(f"{path}: image not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CaptureError(f"{path}: not a readable image")
    if img.dtype not in (np.uint8, np.uint16):
        raise CaptureError(f"{path}: must be 8- or 16-bit unsigned integers, got {img.dtype}")
    if _is_jpeg(path):
        warnings.warn(
            f"{path}: JPEG's lossy compression biases the fit (its block artefacts are "
            "neither blur nor noise); save the camera's images losslessly (PNG, TIFF, BMP)",
            UserWarning,
            stacklevel=3,
        )
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 3:
        if img.shape[2] not in (3, 4):
            raise CaptureError(
                f"{path}: must be gray or colour (3 channels), got {img.shape[2]} channels"
            )
        img = img[..., :3]  # an alpha channel holds no gray levels
    return img


def _warn_plateau(path: Path, values: np.ndarray, top: float) -> None:
    """Warn where the image's maximum, below the container's, is a plateau: a sensor's clip.

    A plateau: at least 20 pixels at the maximum, and at least twice as many as at the next
    level below it that occurs (a clip piles up every level above it; noise does not).
    """
    v = values if values.ndim == 2 else values.max(axis=-1)  # a pixel's brightest channel
    m = float(v.max())
    if not 0 < m < top:
        return
    n = int(np.count_nonzero(v == m))
    below = v[v < m]
    n_next = int(np.count_nonzero(below == below.max())) if below.size else 0
    if n >= _PLATEAU_MIN_PIXELS and n >= 2 * n_next:
        warnings.warn(
            f"{path}: {n} pixels sit at {m:g}, the image's maximum, below the file's {top:g}: "
            f'this looks like a sensor\'s clip level, which is not masked; give "saturation": '
            f"{m:g} in capture.json if it is one",
            UserWarning,
            stacklevel=4,
        )


def _to_gray(
    path: Path, img: np.ndarray, channel: str | None, level: float, warn: bool
) -> np.ndarray:
    """The float64 (H, W) gray levels of a raw image, as `channel` says.

    "gray" is the luminance with OpenCV's BGR → gray weights, in floating point; a pixel with
    any channel at or above the saturation `level` is set to `level` (its luminance is
    unknown, so it stays masked). `warn`: look for a clip plateau below the container's top.
    """
    top = float(np.iinfo(img.dtype).max)
    if img.ndim == 2:
        values = img
    elif channel is None:
        if not np.all(img == img[..., :1]):
            raise CaptureError(
                f"{path}: must be grayscale, got 3 channels that differ; "
                '"channel" in capture.json ("gray", "red", "green" or "blue") selects one, '
                "or convert it to the camera's gray levels first"
            )
        values = img[..., 0]  # gray stored as colour: nothing is invented by taking one channel
    elif channel == "gray":
        values = img
    else:
        values = img[..., _BGR_INDEX[channel]]
    if warn:
        _warn_plateau(path, values, top)
    if values.ndim == 2:
        return values.astype(np.float64)
    gray = values.astype(np.float64) @ _GRAY_WEIGHTS
    gray[np.any(values >= level, axis=-1)] = level
    return gray


@dataclass(frozen=True)
class _CaptureJson:
    """capture.json's content, validated (file names as written, relative to the folder)."""

    radius_mm: float
    polarity: str
    moments: int
    hints: list[tuple[tuple[float, float], tuple[float, float]]] | None
    hint_ids: list[str | int | float] | None
    left: str | None
    right: str | None
    calibration: tuple[str, ...] | None
    channel: str | None
    saturation: float | None
    sequence: SequenceSpec | None = None


def _override(where: str, key: str, v: Any) -> Any:
    """An override of capture.json's `key` (a keyword of `load_capture`), checked against
    that key's schema."""
    why = value_problem(v, "capture", key)
    if why is not None:
        raise CaptureError(f"{where} {why}")
    return v


def _parse_capture_json(path: Path, data: Any) -> _CaptureJson:
    """capture.json's content, validated against its schema (jaxblur/schemas/
    capture.schema.json) and for what a schema does not say: unique hint ids (the hints'
    bounds are checked by `_check_hints`, which needs the images' size)."""
    why = problem(data, "capture")
    if why is not None:
        raise CaptureError(f"{path}: {why}")
    target = data["target"]
    hints = hint_ids = None
    if data.get("targets") is not None:
        hints, hint_ids = [], []
        for i, t in enumerate(data["targets"]):
            hid = t.get("id", i)
            if hid in hint_ids:
                raise CaptureError(
                    f"{path}: key `targets[{i}].id` = {hid!r} is the id of "
                    f"`targets[{hint_ids.index(hid)}]` too; ids must be unique"
                )
            hint_ids.append(hid)
            hints.append(tuple((float(t[s][0]), float(t[s][1])) for s in ("left_px", "right_px")))
    images = data.get("images") or {}
    calibration = data.get("calibration")
    if isinstance(calibration, str):
        calibration = (calibration,)
    elif calibration is not None:
        calibration = tuple(calibration)
    saturation = data.get("saturation")
    sequence = None
    if data.get("sequence") is not None:
        q = data["sequence"]
        for key in ("images", "targets"):
            if data.get(key) is not None:
                raise CaptureError(
                    f"{path}: keys `sequence` and `{key}` are both given; a sequence names its "
                    "frames by `sequence.left`/`sequence.right`"
                    + (" and is fitted without hints" if key == "targets" else "")
                )
        sequence = SequenceSpec(
            left=q["left"],
            right=q["right"],
            first=int(q.get("first") or 0),
            count=None if q.get("count") is None else int(q["count"]),
            frame_rate_hz=float(q["frame_rate_hz"]),
            exposure_s=float(q["exposure_s"]),
        )
        if sequence.exposure_s > 1.0 / sequence.frame_rate_hz * (1.0 + 1e-9):
            raise CaptureError(
                f"{path}: key `sequence.exposure_s` = {sequence.exposure_s:g} s exceeds the "
                f"frame period 1/`sequence.frame_rate_hz` = {1.0 / sequence.frame_rate_hz:g} s"
            )
    return _CaptureJson(
        radius_mm=float(target["radius_mm"]),
        polarity=target["polarity"],
        moments=int(data.get("moments", 16)),
        hints=hints,
        hint_ids=hint_ids,
        left=images.get("left"),
        right=images.get("right"),
        calibration=calibration,
        channel=data.get("channel"),
        saturation=None if saturation is None else float(saturation),
        sequence=sequence,
    )


def _check_hints(path: Path, hints, image_size: tuple[int, int]) -> None:
    w, h = image_size
    for i, pair in enumerate(hints or ()):
        for side, (u, v) in zip(("left_px", "right_px"), pair, strict=True):
            if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
                raise CaptureError(
                    f"{path}: key `targets[{i}].{side}` = {[u, v]} lies outside the {w}×{h} image"
                )


def _rel(path: Path, folder: Path) -> str:
    """`path` relative to `folder` where it lies inside it (for messages that name both)."""
    try:
        return str(path.relative_to(folder))
    except ValueError:
        return str(path)


def _read_capture_json(folder: Path) -> tuple[Path, _CaptureJson]:
    if not folder.is_dir():
        raise CaptureError(f"{folder}: capture folder not found")
    cj = folder / "capture.json"
    if not cj.is_file():
        raise CaptureError(f"{cj}: not found")
    try:
        data = json.loads(cj.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CaptureError(f"{cj}: not valid JSON ({e})") from e
    return cj, _parse_capture_json(cj, data)


def is_sequence(folder: str | os.PathLike) -> bool:
    """Whether the capture folder's capture.json describes a sequence (`load_sequence`);
    `CaptureError` for a folder without a valid capture.json."""
    return _read_capture_json(Path(folder))[1].sequence is not None


@dataclass(frozen=True)
class _Reading:
    """How a capture's images are read: the settings and overrides common to its frames."""

    folder: Path
    cj: Path
    spec: _CaptureJson
    calibration_paths: tuple[Path, ...]
    channel: str | None
    saturation: float | None
    sat_where: str


def _reading(folder: Path, cj: Path, spec: _CaptureJson, calibration, channel, saturation):
    if calibration is not None:
        calib_paths = _calibration_paths(calibration)
    else:
        names = spec.calibration or (_DEFAULT_FILES["calibration"],)
        calib_paths = tuple(folder / n for n in names)
    if channel is not None:
        channel = _override("the `channel` override", "channel", channel)
    else:
        channel = spec.channel
    if saturation is not None:
        saturation = float(_override("the `saturation` override", "saturation", saturation))
        sat_where = "the `saturation` override"
    else:
        saturation, sat_where = spec.saturation, f"{cj}: key `saturation`"
    return _Reading(folder, cj, spec, calib_paths, channel, saturation, sat_where)


def _pair(
    how: _Reading,
    rig: StereoRig,
    size_path: Path,
    raws: tuple[np.ndarray, np.ndarray],
    names: tuple[Path, Path],
    warn_plateau: bool = True,
):
    """(left, right gray levels, bits, saturation level, rig with image_size) of one pair of
    raw images, checked against each other and the calibration."""
    folder = how.folder
    (raw_l, raw_r), (lp, rp) = raws, names
    if raw_l.shape[:2] != raw_r.shape[:2] or raw_l.dtype != raw_r.dtype:
        raise CaptureError(
            f"{folder}: {_rel(lp, folder)} ({raw_l.shape[1]}×{raw_l.shape[0]}, {raw_l.dtype}) "
            f"and {_rel(rp, folder)} ({raw_r.shape[1]}×{raw_r.shape[0]}, {raw_r.dtype}) differ"
        )
    top = float(np.iinfo(raw_l.dtype).max)
    bits = 8 if raw_l.dtype == np.uint8 else 16
    saturation = how.saturation
    if saturation is not None and saturation > top:
        raise CaptureError(
            f"{how.sat_where} = {saturation:g} exceeds the {bits}-bit images' maximum {top:g}"
        )
    level = top if saturation is None else saturation
    warn = saturation is None and warn_plateau
    gl = _to_gray(lp, raw_l, how.channel, level, warn)
    gr = _to_gray(rp, raw_r, how.channel, level, warn)
    size = (gl.shape[1], gl.shape[0])
    if rig.image_size is None:
        rig = dataclasses.replace(rig, image_size=size)
    elif rig.image_size != size:
        raise CaptureError(
            f"{size_path}: key `image_size` {list(rig.image_size)} disagrees with "
            f"{_rel(lp, folder)} and {_rel(rp, folder)}, which are {size[0]}×{size[1]} (w×h)"
        )
    return gl, gr, bits, level, rig


def _capture(how: _Reading, rig, pair, names: tuple[Path, Path]) -> Capture:
    gl, gr, bits, level, rig = pair
    spec = how.spec
    return Capture(
        folder=how.folder,
        rig=rig,
        left=gl,
        right=gr,
        bit_depth=bits,
        saturation=level,
        image_paths=names,
        calibration_paths=how.calibration_paths,
        channel=how.channel,
        radius_mm=spec.radius_mm,
        polarity=spec.polarity,
        moments=spec.moments,
        hints=spec.hints,
        hint_ids=spec.hint_ids,
    )


def load_capture(
    folder: str | os.PathLike,
    *,
    left: str | os.PathLike | None = None,
    right: str | os.PathLike | None = None,
    calibration: str | os.PathLike | Sequence[str | os.PathLike] | None = None,
    channel: str | None = None,
    saturation: float | None = None,
) -> Capture:
    """Read and validate a capture folder (the input contract of docs/formats.md).

    capture.json names the target and may name the files (``"images"``, ``"calibration"``,
    relative to the folder; calibration.yaml, left.png and right.png by default), the
    ``"channel"`` of colour images and the ``"saturation"`` level. The keywords override
    capture.json (as `jaxblur fit`'s flags do); their paths are taken as given (relative to
    the current directory, not the folder). A folder whose capture.json has a
    ``"sequence"`` is read by `load_sequence`.

    Raises `CaptureError` naming the file (and key) for a missing or malformed file, an
    image that is not 8- or 16-bit, a colour image whose channels differ without a
    channel, left and right images that differ in size or depth, a calibration image_size
    that disagrees with the images, and any capture.json key out of its contract. Warns
    (UserWarning) for a JPEG image, and where no saturation is given and an image's
    maximum is a plateau of ≥ 20 pixels below the container's maximum (a sensor's clip).
    """
    folder = Path(folder)
    cj, spec = _read_capture_json(folder)
    if spec.sequence is not None:
        raise CaptureError(
            f"{cj}: key `sequence`: this folder is a sequence of frames; read it with "
            "`jaxblur.io.load_sequence` (`jaxblur fit` does)"
        )
    how = _reading(folder, cj, spec, calibration, channel, saturation)
    lp, rp = (
        Path(override) if override is not None else folder / (named or _DEFAULT_FILES[side])
        for side, override, named in (("left", left, spec.left), ("right", right, spec.right))
    )
    rig, size_path = _read_calibration(how.calibration_paths)
    pair = _pair(how, rig, size_path, (_read_raw(lp), _read_raw(rp)), (lp, rp))
    _check_hints(cj, spec.hints, (pair[0].shape[1], pair[0].shape[0]))
    return _capture(how, rig, pair, (lp, rp))


# ----------------------------------------------------------------------------- sequences
@dataclass(frozen=True)
class SequenceSpec:
    """capture.json's ``"sequence"``: each camera's frames as a printf-style file pattern
    (``"cam0/frame_%06d.tiff"``, relative to the folder) or one video file, the frames to
    fit (`first`, `count`: frame numbers, or indices into a video), the frame rate and each
    frame's exposure."""

    left: str
    right: str
    first: int
    count: int | None
    frame_rate_hz: float
    exposure_s: float


class FrameError(CaptureError):
    """One frame of a sequence cannot be read (missing, unreadable, another size): the frame
    is skipped and the run goes on."""


_PATTERN = re.compile(r"%(0?\d*)d")


def _frame_source(folder: Path, cj: Path, side: str, text: str):
    """A camera's frames: a `_Pattern` (a printf-style file pattern) or a `_Video`."""
    hits = _PATTERN.findall(text)
    rest = _PATTERN.sub("", text)
    if len(hits) > 1 or "%" in rest.replace("%%", ""):
        raise CaptureError(
            f"{cj}: key `sequence.{side}` = {text!r} must hold one frame number as %d or %0Nd "
            "(e.g. cam0/frame_%06d.tiff), or name a video file"
        )
    if hits:
        return _Pattern(folder, text)
    path = folder / text
    if not path.is_file():
        raise CaptureError(f"{cj}: key `sequence.{side}`: {path}: video file not found")
    return _Video(path)


@dataclass(frozen=True)
class _Pattern:
    folder: Path
    pattern: str

    def path(self, frame: int) -> Path:
        return self.folder / (self.pattern % frame)

    def numbers(self) -> list[int]:
        """The frame numbers of the files the pattern matches."""
        glob = _PATTERN.sub("*", self.pattern).replace("%%", "%")
        rx = re.compile(
            "^"
            + "(\\d+)".join(
                re.escape(p.replace("%%", "%")) for p in _PATTERN.split(self.pattern)[::2]
            )
            + "$"
        )
        found = []
        for p in self.folder.glob(glob):
            m = rx.match(p.relative_to(self.folder).as_posix())
            if m:
                found.append(int(m.group(1)))
        return sorted(found)

    def read(self, frame: int) -> tuple[np.ndarray, Path]:
        path = self.path(frame)
        try:
            return _read_raw(path), path
        except CaptureError as e:
            raise FrameError(str(e)) from e


class _Video:
    """A video file read through OpenCV, frame by frame (sequential reads stay cheap)."""

    def __init__(self, path: Path):
        self.path = path
        self._cap = None
        self._next = None

    def _open(self):
        if self._cap is None:
            self._cap = cv2.VideoCapture(str(self.path))
            if not self._cap.isOpened():
                raise CaptureError(f"{self.path}: OpenCV cannot read this video")
            self._next = 0
        return self._cap

    def numbers(self) -> list[int]:
        n = int(self._open().get(cv2.CAP_PROP_FRAME_COUNT))
        return list(range(max(n, 0)))

    def read(self, frame: int) -> tuple[np.ndarray, Path]:
        cap = self._open()
        if frame != self._next:
            cap.set(cv2.CAP_PROP_POS_FRAMES, frame)
        ok, img = cap.read()
        self._next = frame + 1
        if not ok or img is None:
            self._next = None
            raise FrameError(f"{self.path}: frame {frame} cannot be read")
        if img.ndim == 3 and img.shape[2] == 3 and np.all(img == img[..., :1]):
            img = img[..., 0]
        return img, self.path


@dataclass(eq=False)
class SequenceCapture:
    """A validated sequence folder: the rig, the target, the frames to fit, and `frame(k)`
    to read frame k as a `Capture` (one pair at a time: memory does not grow with the
    frames). `time_s(k)`: the start of frame k's exposure, (k − first) / frame_rate_hz."""

    folder: Path
    rig: StereoRig
    spec: SequenceSpec
    frames: tuple[int, ...]
    radius_mm: float
    polarity: str
    moments: int
    calibration_paths: tuple[Path, ...]
    _how: _Reading = dataclasses.field(repr=False)
    _sources: tuple = dataclasses.field(repr=False)
    _size_path: Path = dataclasses.field(repr=False)

    @property
    def image_size(self) -> tuple[int, int]:
        return tuple(self.rig.image_size)

    def time_s(self, frame: int) -> float:
        return (frame - self.spec.first) / self.spec.frame_rate_hz

    def frame(self, k: int) -> Capture:
        """Frame k's pair; `FrameError` naming the file where it is missing, unreadable, or
        not the size of the sequence's first frame."""
        (raw_l, lp), (raw_r, rp) = (src.read(k) for src in self._sources)
        try:
            # The plateau warning is for a single pair: frame after frame it would repeat.
            pair = _pair(self._how, self.rig, self._size_path, (raw_l, raw_r), (lp, rp), False)
        except CaptureError as e:
            raise FrameError(f"frame {k}: {e}") from e
        return _capture(self._how, self.rig, pair, (lp, rp))


def load_sequence(
    folder: str | os.PathLike,
    *,
    calibration: str | os.PathLike | Sequence[str | os.PathLike] | None = None,
    channel: str | None = None,
    saturation: float | None = None,
) -> SequenceCapture:
    """Read and validate a sequence folder: capture.json with a ``"sequence"`` (docs/
    formats.md) beside the calibration.

    Everything a run needs before its first fit is checked here: `CaptureError` names the
    key for a frame rate or exposure that is missing or not positive (or an exposure longer
    than the frame period), a pattern that matches no file of the frames asked for, a
    video OpenCV cannot open, and the first readable frame must agree with the
    calibration's image_size. A single missing or unreadable frame is not an error here:
    `SequenceCapture.frame` raises `FrameError` for it, and a run skips it.
    """
    folder = Path(folder)
    cj, spec = _read_capture_json(folder)
    seq = spec.sequence
    if seq is None:
        raise CaptureError(f"{cj}: has no key `sequence`; read a single pair with load_capture")
    how = _reading(folder, cj, spec, calibration, channel, saturation)
    sources = tuple(
        _frame_source(folder, cj, side, text)
        for side, text in (("left", seq.left), ("right", seq.right))
    )
    found = [set(src.numbers()) for src in sources]
    if seq.count is not None:
        frames = tuple(range(seq.first, seq.first + seq.count))
    else:
        frames = tuple(sorted(k for k in found[0] | found[1] if k >= seq.first))
    for side, text, have in zip(("left", "right"), (seq.left, seq.right), found, strict=True):
        if not have.intersection(frames):
            span = f"frames {frames[0]}–{frames[-1]}" if frames else f"frames from {seq.first}"
            raise CaptureError(
                f"{cj}: key `sequence.{side}` = {text!r} matches no file of {span} in {folder}"
            )
    rig, size_path = _read_calibration(how.calibration_paths)
    # The first pair both cameras have fixes the image size the others must have.
    first = min(found[0] & found[1] & set(frames), default=None)
    if first is None:
        raise CaptureError(f"{cj}: key `sequence`: no frame of {len(frames)} has both images")
    raws = [src.read(first) for src in sources]
    pair = _pair(how, rig, size_path, (raws[0][0], raws[1][0]), (raws[0][1], raws[1][1]))
    return SequenceCapture(
        folder=folder,
        rig=pair[4],
        spec=seq,
        frames=frames,
        radius_mm=spec.radius_mm,
        polarity=spec.polarity,
        moments=spec.moments,
        calibration_paths=how.calibration_paths,
        _how=how,
        _sources=sources,
        _size_path=size_path,
    )


def _atomic_write_text(path: Path, text: str) -> None:
    # A reader (or a crash) never sees a half-written file: write a temporary file in the
    # same directory (same filesystem, so the rename is atomic) and os.replace it.
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp makes the file private (0600): give it the mode of any new file instead.
        umask = os.umask(0o022)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "w", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _jsonable(x):
    """NumPy / JAX values → plain JSON values; NaN and ±inf → null (JSON has neither)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (str, bool)) or x is None:
        return x
    if isinstance(x, Path):
        return str(x)
    if hasattr(x, "__array__") or isinstance(x, np.generic):
        a = np.asarray(x)
        if a.dtype == np.bool_:
            return a.tolist()
        if a.ndim == 0:
            return _jsonable(a.item())
        return [_jsonable(v) for v in a.tolist()]
    if isinstance(x, numbers.Integral):
        return int(x)
    if isinstance(x, numbers.Real):
        return float(x) if math.isfinite(x) else None
    raise TypeError(f"cannot write a {type(x).__name__} to JSON: {x!r}")


def write_result(path: str | os.PathLike, result: dict) -> None:
    """Write a result dict (the output contract of docs/formats.md) as JSON, atomically.

    NumPy and JAX arrays become lists; non-finite numbers become null.
    """
    if not isinstance(result, dict):
        raise TypeError(f"`result` must be a dict, got {type(result).__name__}")
    _atomic_write_text(Path(path), json.dumps(_jsonable(result), indent=2, allow_nan=False) + "\n")


def write_capture(
    folder: str | os.PathLike,
    rig: StereoRig,
    left: np.ndarray,
    right: np.ndarray,
    capture_json: dict,
) -> Path:
    """Write a capture folder that `load_capture` reads back (used by synth).

    The default layout: calibration.yaml, left.png, right.png and capture.json. `left` and
    `right` are (H, W) uint8 or uint16 arrays, written as 8- or 16-bit PNGs as their dtype
    says (quantise before calling: a float image is refused rather than guessed at).
    `capture_json` is validated against the contract before anything is written (it may not
    name other files than these). A rig without image_size gets the images' size. Returns
    the folder.
    """
    folder = Path(folder)
    left, right = np.asarray(left), np.asarray(right)
    for name, img in (("left", left), ("right", right)):
        if img.ndim != 2:
            raise ValueError(f"`{name}` must be a (H, W) grayscale image, got shape {img.shape}")
        if img.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"`{name}` must be uint8 or uint16 (quantised), got {img.dtype}")
    if left.shape != right.shape or left.dtype != right.dtype:
        raise ValueError(
            f"`left` {left.shape} {left.dtype} and `right` {right.shape} {right.dtype} must match"
        )
    size = (left.shape[1], left.shape[0])
    if rig.image_size is None:
        rig = dataclasses.replace(rig, image_size=size)
    elif tuple(rig.image_size) != size:
        raise ValueError(f"`rig.image_size` {rig.image_size} disagrees with the images' {size}")
    spec = _parse_capture_json(folder / "capture.json", _jsonable(capture_json))
    _check_hints(folder / "capture.json", spec.hints, size)
    named = {"left": spec.left, "right": spec.right, "calibration": spec.calibration}
    for key, name in named.items():
        if name not in (None, _DEFAULT_FILES[key], (_DEFAULT_FILES[key],)):
            raise ValueError(
                f"`capture_json` names {key} {name!r}, but write_capture writes "
                f"{_DEFAULT_FILES[key]}"
            )
    top = float(np.iinfo(left.dtype).max)
    if spec.saturation is not None and spec.saturation > top:
        raise ValueError(
            f"`capture_json`'s saturation {spec.saturation:g} exceeds the images' maximum {top:g}"
        )
    folder.mkdir(parents=True, exist_ok=True)
    save_calibration(folder / "calibration.yaml", rig)
    for name, img in (("left", left), ("right", right)):
        if not cv2.imwrite(str(folder / f"{name}.png"), img):
            raise CaptureError(f"{folder / (name + '.png')}: OpenCV could not write it")
    _atomic_write_text(folder / "capture.json", json.dumps(_jsonable(capture_json), indent=2))
    return folder


def write_csv(path: str | os.PathLike, columns: Sequence[str], rows: list[dict]) -> None:
    """Write rows (dicts keyed by `columns`) as a CSV file with a header, atomically; None
    and non-finite numbers are written as empty fields."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow(["" if (v := _jsonable(row.get(c))) is None else v for c in columns])
    _atomic_write_text(Path(path), buf.getvalue())


def check_output_path(path: str | os.PathLike, what: str) -> Path:
    """`path` if a file can be written there (atomically, as `write_result` does): not a
    folder, in a folder that exists or can be made and is writable; else `CaptureError`
    naming it. For checking outputs before any long work."""
    path = Path(path)
    if path.is_dir():
        raise CaptureError(f"{path}: {what} is a folder; give a file name")
    parent = path.parent
    existing = parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise CaptureError(f"{path}: {what}: {existing} is not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise CaptureError(f"{path}: {what}: cannot write in {existing}")
    return path
