"""jaxblur: 3D intra-frame motion paths of motion-blurred dots from calibrated stereo pairs."""

from . import (  # noqa: F401
    _config,  # noqa: F401  (turns on float64 before anything is traced)
    deblur,
    detect,
    fit,
    metrics,
    path,
    relax,
    render,
    synth,
)
from ._config import enable_compile_cache
from .camera import Camera, StereoRig, distort, undistort
from .fit import FitConfig, FitResult, fit_batch, solve, stack_problems
from .io import (
    Capture,
    CaptureError,
    load_calibration,
    load_capture,
    save_calibration,
    write_capture,
    write_result,
)
from .metrics import blur_degree, path_error
from .path import PathModel, make_path_model
from .render import DotTarget, Photometry, make_ray_grid, pmp_image, render_smp
from .rotation import euler_to_matrix, matrix_to_euler, matrix_to_rodrigues, rodrigues_to_matrix

__version__ = "0.1.0"

__all__ = [
    "Camera",
    "Capture",
    "CaptureError",
    "DotTarget",
    "FitConfig",
    "FitResult",
    "PathModel",
    "Photometry",
    "StereoRig",
    "blur_degree",
    "distort",
    "enable_compile_cache",
    "euler_to_matrix",
    "fit_batch",
    "load_calibration",
    "load_capture",
    "make_path_model",
    "make_ray_grid",
    "matrix_to_euler",
    "matrix_to_rodrigues",
    "path_error",
    "pmp_image",
    "render_smp",
    "rodrigues_to_matrix",
    "save_calibration",
    "solve",
    "stack_problems",
    "undistort",
    "write_capture",
    "write_result",
]
