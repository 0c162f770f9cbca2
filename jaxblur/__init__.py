"""jaxblur: 3D intra-frame motion paths of motion-blurred dots from calibrated stereo pairs."""

from . import _config  # noqa: F401  (turns on float64 before anything is traced)

__version__ = "0.1.0"
