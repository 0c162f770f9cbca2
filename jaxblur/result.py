"""The output contract: one fitted dot (`FittedTarget`) and the result.json of a capture.

docs/formats.md describes every field of result.json; `result_dict` writes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import __version__
from .detect import Target
from .fit import FitConfig, FitResult
from .io import Capture
from .prepare import Box
from .render import moment_times

__all__ = ["FittedTarget", "model_name", "result_dict"]


@dataclass
class FittedTarget:
    """One dot's detection, crop boxes and fit.

    id: the dot's index in its capture's fitted dots; boxes: each camera's crop (u0, v0,
    width, height); seconds: the wall time of its fits; model: the path model kept
    (`model_name`); gain: the shot-noise gain its pixels were weighted with, if any."""

    id: int
    target: Target
    boxes: tuple[Box, Box]
    result: FitResult
    seconds: float
    model: str = ""
    gain: float | None = None


def model_name(config: FitConfig, result: FitResult) -> str:
    """The path model a fit kept: "arc", "poly<degree>" (e.g. "poly4"), "spline", "free"."""
    if config.path == "arc" or (config.path == "poly" and int(result.degree) == -1):
        return "arc"
    return f"poly{int(result.degree)}" if config.path == "poly" else config.path


def _moments(t, r, D, D_sd=None) -> list[dict]:
    out = []
    for i in range(len(t)):
        m = {
            "t": float(t[i]),
            "D_mm": np.asarray(D[i]).tolist(),
            "r_rad": np.asarray(r[i]).tolist(),
        }
        if D_sd is not None:
            m["D_sd_mm"] = np.asarray(D_sd[i]).tolist()
        out.append(m)
    return out


def target_dict(f: FittedTarget) -> dict:
    """One entry of result.json's "targets" (world frame, mm, rad)."""
    res = f.result
    t = moment_times(res.D.shape[0])
    return {
        "id": f.id,
        "left_px": np.asarray(f.target.left.centroid).tolist(),
        "right_px": np.asarray(f.target.right.centroid).tolist(),
        "converged": bool(res.converged),
        "path_model": f.model,
        "steps": int(res.steps),
        "residual_rms": float(res.residual_rms),
        "noise_sigma": float(res.noise_sigma),
        "noise_gain": f.gain,
        # Each camera's fitted PSF variance (px², σ² of a Gaussian; 0: held sharp).
        "psf_var_px2": np.asarray(res.photometry)[:, 2].tolist(),
        "crlb_mm": float(res.crlb_mm),
        "seconds": float(f.seconds),
        "flags": list(f.target.flags),
        "crops_px": [list(map(int, b)) for b in f.boxes],
        "moments": _moments(t, res.r, res.D, res.D_sd),
        "initial_moments": _moments(t, res.r0, res.D0),
    }


def result_dict(capture: Capture, fitted: list[FittedTarget], skipped: list[dict]) -> dict:
    """The result.json of a capture (docs/formats.md)."""
    return {
        "jaxblur_version": __version__,
        "capture": str(capture.folder),
        "moments": int(fitted[0].result.D.shape[0]) if fitted else int(capture.moments),
        "targets": [target_dict(f) for f in fitted],
        "skipped": skipped,
    }
