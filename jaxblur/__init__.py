"""jaxblur: 3D intra-frame motion paths of motion-blurred dots from calibrated stereo pairs."""

__version__ = "0.1.0"

from . import (  # noqa: E402, F401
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
from ._config import enable_compile_cache  # noqa: E402
from .camera import Camera, StereoRig, distort, undistort  # noqa: E402
from .fit import FitConfig, FitProblem, FitResult, stack_problems  # noqa: E402
from .io import (  # noqa: E402
    Capture,
    CaptureError,
    load_calibration,
    load_capture,
    save_calibration,
    write_capture,
    write_result,
)
from .metrics import blur_degree, path_error  # noqa: E402
from .path import PathModel, make_path_model  # noqa: E402
from .pipeline import DotEvent, Settings, fit_capture  # noqa: E402
from .prepare import PreparedCapture, prepare_capture, prepare_problem  # noqa: E402
from .render import DotTarget, Photometry, make_ray_grid, pmp_image, render_smp  # noqa: E402
from .result import FittedTarget, result_dict  # noqa: E402
from .rotation import (  # noqa: E402
    euler_to_matrix,
    matrix_to_euler,
    matrix_to_rodrigues,
    rodrigues_to_matrix,
)
from .search import Plan, SearchSettings, fit_batch, solve  # noqa: E402

__all__ = [
    "Camera",
    "Capture",
    "CaptureError",
    "DotEvent",
    "DotTarget",
    "FitConfig",
    "FitProblem",
    "FitResult",
    "FittedTarget",
    "PathModel",
    "Photometry",
    "Plan",
    "PreparedCapture",
    "SearchSettings",
    "Settings",
    "StereoRig",
    "blur_degree",
    "distort",
    "enable_compile_cache",
    "euler_to_matrix",
    "fit_batch",
    "fit_capture",
    "load_calibration",
    "load_capture",
    "make_path_model",
    "make_ray_grid",
    "matrix_to_euler",
    "matrix_to_rodrigues",
    "path_error",
    "pmp_image",
    "prepare_capture",
    "prepare_problem",
    "render_smp",
    "result_dict",
    "rodrigues_to_matrix",
    "save_calibration",
    "solve",
    "stack_problems",
    "undistort",
    "write_capture",
    "write_result",
]
