"""jaxblur: 3D intra-frame motion paths of motion-blurred dots from calibrated stereo pairs.

The public names below are imported on first use (PEP 562): ``import jaxblur`` and the
``jaxblur`` command's parser (``jaxblur --help``) import neither JAX nor OpenCV. Any
module of jaxblur that computes with JAX turns on ``jax_enable_x64`` when it is imported
(`jaxblur._config`), and so does ``import jaxblur`` where JAX is already imported.
"""

from __future__ import annotations

import importlib
import sys
from typing import TYPE_CHECKING

__version__ = "0.1.0"

# Each public name and the module that defines it.
_NAMES = {
    "enable_compile_cache": "_config",
    "compile_count": "_config",
    "load_sequence": "io",
    "SequenceCapture": "io",
    "fit_sequence": "sequence",
    "finish_sequence": "sequence",
    "Camera": "camera",
    "StereoRig": "camera",
    "distort": "camera",
    "undistort": "camera",
    "FitConfig": "fit",
    "FitProblem": "fit",
    "FitResult": "fit",
    "stack_problems": "fit",
    "Capture": "io",
    "CaptureError": "io",
    "load_calibration": "io",
    "load_capture": "io",
    "save_calibration": "io",
    "write_capture": "io",
    "write_result": "io",
    "blur_degree": "metrics",
    "path_error": "metrics",
    "PathModel": "path",
    "make_path_model": "path",
    "DotEvent": "pipeline",
    "Settings": "pipeline",
    "fit_capture": "pipeline",
    "PreparedCapture": "prepare",
    "prepare_capture": "prepare",
    "prepare_problem": "prepare",
    "DotTarget": "render",
    "Photometry": "render",
    "make_ray_grid": "render",
    "pmp_image": "render",
    "render_smp": "render",
    "FittedTarget": "result",
    "result_dict": "result",
    "euler_to_matrix": "rotation",
    "matrix_to_euler": "rotation",
    "matrix_to_rodrigues": "rotation",
    "rodrigues_to_matrix": "rotation",
    "Plan": "search",
    "SearchSettings": "search",
    "fit_batch": "search",
    "solve": "search",
}
# Submodules reachable as attributes (``jaxblur.io.load_capture``) without an import of their own.
_SUBMODULES = (
    "autodiff",
    "camera",
    "deblur",
    "detect",
    "diagnostics",
    "fit",
    "formats",
    "io",
    "metrics",
    "path",
    "pipeline",
    "plot",
    "prepare",
    "relax",
    "render",
    "result",
    "rotation",
    "search",
    "sequence",
    "synth",
)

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
    "SequenceCapture",
    "Settings",
    "StereoRig",
    "blur_degree",
    "compile_count",
    "distort",
    "enable_compile_cache",
    "euler_to_matrix",
    "fit_batch",
    "fit_capture",
    "finish_sequence",
    "fit_sequence",
    "load_calibration",
    "load_capture",
    "load_sequence",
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

if "jax" in sys.modules:  # JAX is loaded already: float64 at once, as the modules would do
    from . import _config  # noqa: F401


def __getattr__(name: str):
    module = _NAMES.get(name)
    if module is not None:
        return getattr(importlib.import_module(f".{module}", __name__), name)
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__) | set(_SUBMODULES))


if TYPE_CHECKING:  # pragma: no cover - for type checkers and editors
    from ._config import compile_count, enable_compile_cache
    from .camera import Camera, StereoRig, distort, undistort
    from .fit import FitConfig, FitProblem, FitResult, stack_problems
    from .io import (
        Capture,
        CaptureError,
        SequenceCapture,
        load_calibration,
        load_capture,
        load_sequence,
        save_calibration,
        write_capture,
        write_result,
    )
    from .metrics import blur_degree, path_error
    from .path import PathModel, make_path_model
    from .pipeline import DotEvent, Settings, fit_capture
    from .prepare import PreparedCapture, prepare_capture, prepare_problem
    from .render import DotTarget, Photometry, make_ray_grid, pmp_image, render_smp
    from .result import FittedTarget, result_dict
    from .rotation import (
        euler_to_matrix,
        matrix_to_euler,
        matrix_to_rodrigues,
        rodrigues_to_matrix,
    )
    from .search import Plan, SearchSettings, fit_batch, solve
    from .sequence import finish_sequence, fit_sequence
