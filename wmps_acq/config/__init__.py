"""Configuration of the acquisition service (service contract sections 1-2).

`load_config` is the one way to read a service configuration (TOML file +
``WMPS_`` environment + calibration file); `load_setup` reads a bare
measurement setup (transmitters, objects, points). Both raise
`ConfigFileError`, a `wmps_acq.errors.ConfigError` carrying every problem.
"""

from wmps_acq.config.calibration_file import (
    CalibratedTransmitter,
    CalibrationFile,
    CalibrationHeader,
    read_calibration,
    write_calibration,
)
from wmps_acq.config.extrinsic_uncertainty import IntrinsicResponse, JointCovariance
from wmps_acq.config.loading import load_config, load_setup
from wmps_acq.config.models import (
    DEFAULT_TICK_HZ,
    AssemblerConfig,
    InputConfig,
    MqttConfig,
    ObjectConfig,
    PointConfig,
    ProcessorConfig,
    ReceiverConfig,
    SerialInputConfig,
    ServiceConfig,
    SetupConfig,
    SolverConfig,
    TrackingConfig,
    TransmitterConfig,
    UdpInputConfig,
)
from wmps_acq.config.problems import ConfigFileError

__all__ = [
    "DEFAULT_TICK_HZ",
    "AssemblerConfig",
    "CalibratedTransmitter",
    "CalibrationFile",
    "CalibrationHeader",
    "ConfigFileError",
    "InputConfig",
    "IntrinsicResponse",
    "JointCovariance",
    "MqttConfig",
    "ObjectConfig",
    "PointConfig",
    "ProcessorConfig",
    "ReceiverConfig",
    "SerialInputConfig",
    "ServiceConfig",
    "SetupConfig",
    "SolverConfig",
    "TrackingConfig",
    "TransmitterConfig",
    "UdpInputConfig",
    "load_config",
    "load_setup",
    "read_calibration",
    "write_calibration",
]
