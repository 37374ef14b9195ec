"""Pure numpy measurement model of the tripod micro-CMM (never imports rclpy)."""

from .model.config import CmmConfig, ConfigError, Tolerances
from .model.config_file import load_config
from .model.errormodel import K95_3D, jacobian, output_covariance, principal_sigma
from .model.geometry import PRESETS, Geometry, GeometryError, preset
from .model.kinematics import (
    InconsistentLengthsError,
    KinematicsError,
    forward,
    forward_masked,
    inverse,
)
from .model.layout import PARAMETER_NAMES

__all__ = [
    'CmmConfig', 'ConfigError', 'load_config',
    'K95_3D', 'jacobian', 'output_covariance', 'principal_sigma',
    'PARAMETER_NAMES', 'PRESETS', 'Geometry', 'GeometryError', 'Tolerances', 'preset',
    'InconsistentLengthsError', 'KinematicsError', 'forward', 'forward_masked', 'inverse',
]
