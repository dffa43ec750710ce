"""The registration layer, below the graph and the alignments: small_gicp GICP/VGICP
(``gicp``), the covariance model and its calibration (``covariance``), LiDAR submaps
(``submaps``) and DSM targets (``dsm_target``). See docs/registration.md."""

from geoalign.registration.config import AXIS_NAMES, RegistrationConfig, RegistrationType
from geoalign.registration.covariance import (
    calibrate_covariance_scale,
    covariance_from_hessian,
    nees,
    reframe_covariance,
    tangent_error,
    translation_adjoint,
)
from geoalign.registration.gicp import PreparedCloud, RegistrationResult, horizontal_centre, prepare, register

__all__ = [
    "AXIS_NAMES",
    "PreparedCloud",
    "RegistrationConfig",
    "RegistrationResult",
    "RegistrationType",
    "calibrate_covariance_scale",
    "covariance_from_hessian",
    "horizontal_centre",
    "nees",
    "prepare",
    "reframe_covariance",
    "register",
    "tangent_error",
    "translation_adjoint",
]
