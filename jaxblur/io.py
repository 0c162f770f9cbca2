"""Files at the edges: the capture folder (input contract), calibrations, results.

The capture folder (docs/formats.md)::

    CAPTURE/
      calibration.yaml   OpenCV FileStorage YAML: K1, D1, K2, D2, R, T, image_size [w, h]
      left.png, right.png   grayscale, 8- or 16-bit
      capture.json       {"target": {"kind": "dot", "radius_mm": 5.0, "polarity": "bright"},
                          "moments": 16, "targets": [{"left_px": [u, v], "right_px": [u, v]}]}

Everything read is validated here, once, so that the numerical code never sees a malformed
input: each problem raises `CaptureError` (a `ValueError`) naming the file and the key.

Colour images are an error, not converted: the SMP model fits gray levels as the sensor
recorded them, and a weighted RGB → gray conversion would invent levels (and rescale the
noise) that the camera never produced. A 3-channel file whose channels are all identical
(a gray image saved as RGB by some tool) carries no invented information and is accepted.
"""

from __future__ import annotations

import csv
import io
import json
import math
import numbers
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from jaxtyping import Float

from .camera import StereoRig

__all__ = [
    "Capture",
    "CaptureError",
    "load_calibration",
    "save_calibration",
    "load_capture",
    "write_capture",
    "write_result",
    "write_csv",
    "check_output_path",
]

_CALIB_KEYS = ("K1", "D1", "K2", "D2", "R", "T", "image_size")


class CaptureError(ValueError):
    """A capture folder, calibration or result file that breaks the contract of docs/formats.md."""


# ---------------------------------------------------------------------------- calibration
def _read_filestorage(path: Path) -> dict[str, Any]:
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:
        # OpenCV raises cv2.error chained into a SystemError on a YAML syntax error.
        cause = e.__cause__ if e.__cause__ is not None else e
        raise CaptureError(f"{path}: not a readable OpenCV FileStorage file ({cause})") from e
    if not fs.isOpened():
        raise CaptureError(f"{path}: OpenCV FileStorage could not open it")
    out: dict[str, Any] = {}
    try:
        for key in _CALIB_KEYS:
            node = fs.getNode(key)
            if node.empty():
                continue
            if node.isSeq():
                out[key] = [node.at(i).real() for i in range(node.size())]
            elif node.isMap():
                out[key] = node.mat()
            elif node.isReal() or node.isInt():
                out[key] = node.real()
            else:
                raise CaptureError(f"{path}: key `{key}` is neither a matrix nor a list")
    finally:
        fs.release()
    return out


def _read_json_calibration(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CaptureError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(data, dict):
        raise CaptureError(f"{path}: must hold a JSON object with keys {', '.join(_CALIB_KEYS)}")
    return data


def _matrix(path: Path, data: dict, key: str, shapes: tuple[tuple[int, ...], ...]) -> np.ndarray:
    """data[key] as a finite float64 array of one of `shapes` (flattened when 1-D is asked)."""
    if key not in data or data[key] is None:
        raise CaptureError(f"{path}: missing key `{key}`")
    try:
        a = np.asarray(data[key], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise CaptureError(f"{path}: key `{key}` is not a numeric matrix ({e})") from e
    for shape in shapes:
        if len(shape) == 1 and a.size == shape[0] and (a.ndim == 1 or 1 in a.shape):
            a = a.reshape(shape)
            break
        if a.shape == shape:
            break
    else:
        want = " or ".join("×".join(map(str, s)) for s in shapes)
        raise CaptureError(f"{path}: key `{key}` must be {want}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise CaptureError(f"{path}: key `{key}` has a non-finite entry: {a.tolist()}")
    return a


def _check_K(path: Path, key: str, K: np.ndarray) -> None:
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CaptureError(
            f"{path}: key `{key}` must have positive fx, fy, got {K[0, 0]}, {K[1, 1]}"
        )
    if K[1, 0] != 0 or np.any(K[2] != (0.0, 0.0, 1.0)):
        raise CaptureError(f"{path}: key `{key}` must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")


def _dist(path: Path, data: dict, key: str) -> np.ndarray:
    d = _matrix(path, data, key, ((4,), (5,), (8,), (12,), (14,)))
    if d.size > 5 and np.any(d[5:] != 0):
        # The rational, thin-prism and tilt terms are not modelled: refuse rather than drop.
        raise CaptureError(
            f"{path}: key `{key}` has {d.size} coefficients with non-zero terms beyond k3; "
            "jaxblur models (k1, k2, p1, p2, k3) only"
        )
    return d[:5]


def load_calibration(path: str | os.PathLike) -> StereoRig:
    """The `StereoRig` of a stereo calibration file (OpenCV FileStorage YAML, or JSON).

    Keys K1, D1, K2, D2, R, T and image_size [w, h], as ``cv2.stereoCalibrate`` returns
    them (X_right = R · X_left + T, T in mm); the world frame is the left camera's. R may be
    a 3×3 matrix or a Rodrigues vector. A ``.json`` file holds the same keys as nested lists.
    Raises `CaptureError` naming the file and key for a missing file or key, a matrix of the
    wrong shape, a non-finite entry or an R that is not a rotation.
    """
    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"{path}: calibration file not found")
    data = (
        _read_json_calibration(path) if path.suffix.lower() == ".json" else _read_filestorage(path)
    )
    K1 = _matrix(path, data, "K1", ((3, 3),))
    K2 = _matrix(path, data, "K2", ((3, 3),))
    _check_K(path, "K1", K1)
    _check_K(path, "K2", K2)
    D1 = _dist(path, data, "D1")
    D2 = _dist(path, data, "D2")
    R = _matrix(path, data, "R", ((3, 3), (3,)))
    if R.shape == (3, 3):
        err = np.abs(R.T @ R - np.eye(3)).max()
        if err > 1e-6 or np.linalg.det(R) < 0:
            raise CaptureError(
                f"{path}: key `R` is not a rotation matrix (|RᵀR − I| = {err:.2g}, "
                f"det = {np.linalg.det(R):.6g})"
            )
    T = _matrix(path, data, "T", ((3,),))
    size = _matrix(path, data, "image_size", ((2,),))
    if np.any(size <= 0) or np.any(size != np.round(size)):
        raise CaptureError(
            f"{path}: key `image_size` must be two positive integers [w, h], got {size}"
        )
    return StereoRig.from_opencv(K1, D1, K2, D2, R, T, (int(size[0]), int(size[1])))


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
@dataclass(frozen=True, eq=False)
class Capture:
    """One validated capture folder.

    `left` and `right` are float64 (H, W) gray levels as captured (0..255 or 0..65535);
    `hints` is a list of ((u, v) left, (u, v) right) pixel pairs, or None when the capture
    gives none (then every dot seen in both images is to be found).
    """

    folder: Path
    rig: StereoRig
    left: Float[np.ndarray, "H W"]
    right: Float[np.ndarray, "H W"]
    bit_depth: int
    radius_mm: float
    polarity: str
    moments: int
    hints: list[tuple[tuple[float, float], tuple[float, float]]] | None

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return (self.left.shape[1], self.left.shape[0])


def _read_gray(path: Path) -> np.ndarray:
    if not path.is_file():
        raise CaptureError(f"{path}: image not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CaptureError(f"{path}: not a readable image")
    if img.dtype not in (np.uint8, np.uint16):
        raise CaptureError(f"{path}: must be 8- or 16-bit, got {img.dtype}")
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[..., 0]
        elif img.shape[2] == 3 and np.all(img == img[..., :1]):
            img = img[..., 0]  # gray stored as RGB: nothing is invented by taking one channel
        else:
            raise CaptureError(
                f"{path}: must be grayscale, got {img.shape[2]} channels that differ; "
                "convert it to the camera's gray levels first"
            )
    return img


def _is_number(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)


def _parse_capture_json(path: Path, data: Any, image_size: tuple[int, int] | None):
    """(radius_mm, polarity, moments, hints) from capture.json's content, validated."""
    if not isinstance(data, dict):
        raise CaptureError(f"{path}: must hold a JSON object")
    target = data.get("target")
    if not isinstance(target, dict):
        raise CaptureError(f"{path}: missing or malformed key `target` (an object)")
    if target.get("kind") != "dot":
        raise CaptureError(f'{path}: key `target.kind` must be "dot", got {target.get("kind")!r}')
    radius = target.get("radius_mm")
    if not _is_number(radius) or radius <= 0:
        raise CaptureError(f"{path}: key `target.radius_mm` must be a number > 0, got {radius!r}")
    polarity = target.get("polarity")
    if polarity not in ("bright", "dark"):
        raise CaptureError(
            f'{path}: key `target.polarity` must be "bright" or "dark", got {polarity!r}'
        )
    moments = data.get("moments", 16)
    if not isinstance(moments, int) or isinstance(moments, bool) or moments < 1:
        raise CaptureError(f"{path}: key `moments` must be a positive integer, got {moments!r}")
    hints = None
    if data.get("targets") is not None:
        targets = data["targets"]
        if not isinstance(targets, list):
            raise CaptureError(f"{path}: key `targets` must be a list")
        hints = []
        for i, t in enumerate(targets):
            pair = []
            for side in ("left_px", "right_px"):
                uv = t.get(side) if isinstance(t, dict) else None
                if not (isinstance(uv, list) and len(uv) == 2 and all(map(_is_number, uv))):
                    raise CaptureError(
                        f"{path}: key `targets[{i}].{side}` must be [u, v] (finite numbers), "
                        f"got {uv!r}"
                    )
                if image_size is not None and not (
                    -0.5 <= uv[0] <= image_size[0] - 0.5 and -0.5 <= uv[1] <= image_size[1] - 0.5
                ):
                    raise CaptureError(
                        f"{path}: key `targets[{i}].{side}` = {uv} lies outside the "
                        f"{image_size[0]}×{image_size[1]} image"
                    )
                pair.append((float(uv[0]), float(uv[1])))
            hints.append(tuple(pair))
    return float(radius), polarity, moments, hints


def load_capture(folder: str | os.PathLike) -> Capture:
    """Read and validate a capture folder (the input contract of docs/formats.md).

    Raises `CaptureError` naming the file (and key) for a missing or malformed file, a
    colour or non-8/16-bit image, left and right images that differ in size or depth, a
    calibration image_size that disagrees with the images, and any capture.json key out of
    its contract (target.kind "dot", target.radius_mm > 0, target.polarity "bright" or
    "dark", moments a positive integer (16 if absent), optional targets hints).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise CaptureError(f"{folder}: capture folder not found")
    rig = load_calibration(folder / "calibration.yaml")
    left = _read_gray(folder / "left.png")
    right = _read_gray(folder / "right.png")
    if left.shape != right.shape or left.dtype != right.dtype:
        raise CaptureError(
            f"{folder}: left.png ({left.shape[1]}×{left.shape[0]}, {left.dtype}) and right.png "
            f"({right.shape[1]}×{right.shape[0]}, {right.dtype}) differ"
        )
    size = (left.shape[1], left.shape[0])
    if rig.image_size != size:
        raise CaptureError(
            f"{folder}: calibration.yaml image_size {list(rig.image_size)} disagrees with "
            f"left.png/right.png, which are {size[0]}×{size[1]} (w×h)"
        )
    cj = folder / "capture.json"
    if not cj.is_file():
        raise CaptureError(f"{cj}: not found")
    try:
        data = json.loads(cj.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CaptureError(f"{cj}: not valid JSON ({e})") from e
    radius, polarity, moments, hints = _parse_capture_json(cj, data, size)
    return Capture(
        folder=folder,
        rig=rig,
        left=left.astype(np.float64),
        right=right.astype(np.float64),
        bit_depth=8 if left.dtype == np.uint8 else 16,
        radius_mm=radius,
        polarity=polarity,
        moments=moments,
        hints=hints,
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

    `left` and `right` are (H, W) uint8 or uint16 arrays, written as 8- or 16-bit PNGs as
    their dtype says (quantise before calling: a float image is refused rather than
    guessed at). `capture_json` is validated against the contract before anything is
    written. A rig without image_size gets the images' size. Returns the folder.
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
        rig = StereoRig(rig.left, rig.right, size)
    elif tuple(rig.image_size) != size:
        raise ValueError(f"`rig.image_size` {rig.image_size} disagrees with the images' {size}")
    _parse_capture_json(folder / "capture.json", capture_json, size)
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
