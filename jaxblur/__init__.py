"""jaxblur: 3D intra-frame motion paths of motion-blurred dots from calibrated stereo pairs."""

from . import _config  # noqa: F401  (turns on float64 before anything is traced)
from .camera import Camera, StereoRig
from .io import (
    Capture,
    CaptureError,
    load_calibration,
    load_capture,
    save_calibration,
    write_capture,
    write_result,
)

__version__ = "0.1.0"

__all__ = [
    "Camera",
    "Capture",
    "CaptureError",
    "StereoRig",
    "load_calibration",
    "load_capture",
    "save_calibration",
    "write_capture",
    "write_result",
]
