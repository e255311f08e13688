"""The Kobuki (TurtleBot 2) base: protocol codec, kinematics, and the `KobukiDriver`.

The codec and kinematics import nothing beyond the standard library; the driver needs pyserial.
"""

from firmware_bridge.kobuki.codec import (
    COMMAND_TYPES,
    FEEDBACK_TYPES,
    BaseControl,
    BasicSensorData,
    Cliff,
    CodecError,
    ControllerInfo,
    Current,
    DockingIR,
    FirmwareVersion,
    Frame,
    FrameParser,
    GeneralPurposeInput,
    GeneralPurposeOutput,
    GetControllerGain,
    HardwareVersion,
    Inertia,
    ParserStats,
    RawGyro,
    RequestExtra,
    SetControllerGain,
    Sound,
    SoundSequence,
    SubPayload,
    UniqueDeviceID,
    UnknownSubPayload,
    encode_frame,
)
from firmware_bridge.kobuki.diff_drive import (
    TICKS_PER_M,
    WHEELBASE_M,
    base_control_to_velocity,
    clamp_velocity,
    velocity_to_base_control,
)

__all__ = [
    "COMMAND_TYPES",
    "FEEDBACK_TYPES",
    "TICKS_PER_M",
    "WHEELBASE_M",
    "BaseControl",
    "BasicSensorData",
    "Cliff",
    "CodecError",
    "ControllerInfo",
    "Current",
    "DockingIR",
    "FirmwareVersion",
    "Frame",
    "FrameParser",
    "GeneralPurposeInput",
    "GeneralPurposeOutput",
    "GetControllerGain",
    "HardwareVersion",
    "Inertia",
    "KobukiDriver",
    "ParserStats",
    "RawGyro",
    "RequestExtra",
    "SetControllerGain",
    "Sound",
    "SoundSequence",
    "SubPayload",
    "UniqueDeviceID",
    "UnknownSubPayload",
    "base_control_to_velocity",
    "clamp_velocity",
    "encode_frame",
    "velocity_to_base_control",
]


def __getattr__(name: str):
    # the driver pulls in pyserial: load it only when asked for
    if name == "KobukiDriver":
        from firmware_bridge.kobuki.driver import KobukiDriver

        return KobukiDriver
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
