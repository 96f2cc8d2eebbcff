"""System identification from the head controller's record (paper, sections 4 and 4.1).

The head's record holds, at 565 Hz on the head's clock, the pan angle read now and the
latest visual error, which describes the scene T_V ago. So the target angle at t is the pan
angle at t plus the visual error reported T_V later, from this one record alone: no other
machine's clock is involved. A frequency response measured that way is fitted with the
paper's G(s) by nonlinear least squares, for T_A and K_A with K_V, K_C and T_V known (or T_V
as well).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgspec
import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from analysis.model import closed_loop_response
from protocol.messages import FixationModel

FloatArray = npt.NDArray[np.float64]


def reconstruct_target(t_s: npt.ArrayLike, pan_deg: npt.ArrayLike, error_deg: npt.ArrayLike,
                       T_V_s: float, K_V: float = 1.0) -> tuple[FloatArray, FloatArray]:
    """Target angle at each record time t for which a record T_V later exists:
    pan(t) + error(t + T_V) / K_V, the error taken from the last record at or before
    t + T_V (the error is held between fields). Returns (t, target)."""
    t = np.asarray(t_s, dtype=np.float64)
    pan = np.asarray(pan_deg, dtype=np.float64)
    error = np.asarray(error_deg, dtype=np.float64)
    if not (len(t) == len(pan) == len(error)) or len(t) < 2:
        raise ValueError("the record needs at least 2 samples of time, pan and error")
    later = np.searchsorted(t, t + T_V_s, side="right") - 1
    usable = t + T_V_s <= t[-1]
    return t[usable], pan[usable] + error[later[usable]] / K_V


@dataclass(frozen=True, slots=True, kw_only=True)
class ModelFit:
    """Estimates of the actuation constants (and T_V when asked), with one-sigma
    uncertainties from the fit's Jacobian, and the residual."""

    model: FixationModel
    T_A_s: float
    K_A: float
    T_V_s: float
    sigma_T_A_s: float
    sigma_K_A: float
    sigma_T_V_s: float | None
    residual_rms: float  # of |G_measured - G_model|
    converged: bool
    message: str


def fit_g_of_s(freq_hz: npt.ArrayLike, gain: npt.ArrayLike, phase_deg: npt.ArrayLike,
               known: FixationModel, *, fit_T_V: bool = False) -> ModelFit:
    """Fit G(s) to a measured frequency response (complex residuals, scipy least_squares),
    starting from `known`'s T_A and K_A."""
    f = np.asarray(freq_hz, dtype=np.float64)
    measured = np.asarray(gain, dtype=np.float64) * np.exp(
        1j * np.radians(np.asarray(phase_deg, dtype=np.float64)))
    if len(f) < (3 if fit_T_V else 2):
        raise ValueError(f"a fit of {'3' if fit_T_V else '2'} parameters needs more "
                         f"frequencies than the {len(f)} given")

    def model_for(p: FloatArray) -> FixationModel:
        fields = {"T_A_s": float(p[0]), "K_A": float(p[1])}
        if fit_T_V:
            fields["T_V_s"] = float(p[2])
        return msgspec.structs.replace(known, **fields)

    def residual(p: FloatArray) -> FloatArray:
        diff = closed_loop_response(model_for(p), f) - measured
        return np.concatenate([diff.real, diff.imag])

    start = [known.T_A_s, known.K_A] + ([known.T_V_s] if fit_T_V else [])
    bounds = ([1e-4, 1.0] + ([0.0] if fit_T_V else []),
              [1.0, 1000.0] + ([0.5] if fit_T_V else []))
    result = least_squares(residual, start, bounds=bounds, x_scale="jac")
    dof = max(1, 2 * len(f) - len(start))
    rss = float(np.sum(result.fun**2))
    try:
        covariance = np.linalg.inv(result.jac.T @ result.jac) * rss / dof
        sigma = np.sqrt(np.maximum(np.diag(covariance), 0.0))
    except np.linalg.LinAlgError:
        sigma = np.full(len(start), math.inf)
    fitted = model_for(result.x)
    return ModelFit(model=fitted, T_A_s=fitted.T_A_s, K_A=fitted.K_A, T_V_s=fitted.T_V_s,
                    sigma_T_A_s=float(sigma[0]), sigma_K_A=float(sigma[1]),
                    sigma_T_V_s=float(sigma[2]) if fit_T_V else None,
                    residual_rms=math.sqrt(rss / (2 * len(f))),
                    converged=bool(result.success), message=str(result.message))
