"""``make_predictor``: one place that turns settings into a configured predictor."""

from __future__ import annotations

from typing import Literal

from ..physics import FlightModel
from ..settings import Settings
from ._linear import LinearPredictor
from ._priors import default_prior
from ._types import Predictor, Prior
from ._ukf import UkfPredictor


def make_predictor(
    kind: Literal["ukf", "linear"],
    settings: Settings,
    prior: Prior | None = None,
    impact_height: float | None = None,
) -> Predictor:
    """A fresh predictor for the plane ``impact_height`` (m; any height, for offline use on
    recordings), by default the live ``settings.controller.impact_height_m``.

    ``prior`` defaults to ``default_prior(settings)``; C_D, C_M come from ``settings.air``.
    """
    p = settings.predictor
    z_i = settings.controller.impact_height_m if impact_height is None else float(impact_height)
    pr = default_prior(settings) if prior is None else prior
    if kind == "linear":
        return LinearPredictor(
            z_i,
            pr,
            p.measurement_std_m,
            p.linear_process_std,
            settings.air.gravity_m_s2,
            p.outlier_gate_sigma,
        )
    if kind == "ukf":
        model = FlightModel.from_settings(settings.ball, settings.air)
        return UkfPredictor(
            z_i,
            pr,
            model,
            p.measurement_std_m,
            p.ukf_process_std,
            p.ukf_alpha,
            p.step_s,
            p.outlier_gate_sigma,
        )
    raise ValueError(f"make_predictor: kind must be 'ukf' or 'linear', got {kind!r}")
