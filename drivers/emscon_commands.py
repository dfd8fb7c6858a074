"""Every command of the emScon TPI and the layouts of its parameters and answers.

Facts only, no behaviour: for each ``ES_Command`` its code, its C name, the layout of the
parameters a client sends after ``BasicCommandCT`` and the layout of the answer a tracker
sends after ``BasicCommandRT``; and the layouts of the result packets (data types 2, 3, 4,
6, 7, 9, 10, 11) after ``ReturnDataT``.

Source: ``ES_C_API_Def.h`` of the emScon TPI/SDK V3.6 (Leica Geosystems), as mirrored in the
open-source client ``beckjac/emscon_ros`` (``include/emscon_ros/``); cross-checked against
the packet sizes of the pip package ``CESAPI`` 1.1.3, generated from the AT4xx edition of
the same header (every size of the commands it has agrees). The header packs to 4 bytes and
every member is 4 or 8 bytes long or an array of ``unsigned short`` (UTF-16 text) of an even
length, so no layout has padding and ``'<'`` formats match the C layout byte for byte.

Text fields (``unsigned short c...[32]``, ``[128]``) are UTF-16LE, NUL-padded; see
:func:`encode_text` and :func:`decode_text`.

``ES_C_GetStillImage`` (82) answers with a file of variable length; its answer layout here
is only the fixed part (``imageFiletype``, ``lFileSize``).
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from dataclasses import dataclass, field

#: A field's value: ``i`` fields are int, ``d`` fields float, text fields bytes.
Value = int | float | bytes

_FORMAT_OF = {"i": "i", "d": "d", "name": "64s", "comment": "256s"}


@dataclass(frozen=True)
class Layout:
    """Named fields packed little-endian without padding.

    Built from ``"name:kind name:kind ..."`` where kind is ``i`` (32-bit int, also every
    enum, ``long`` and ``ES_BOOL``), ``d`` (double), ``name`` (``unsigned short[32]``) or
    ``comment`` (``unsigned short[128]``).
    """

    spec: str
    names: tuple[str, ...] = field(init=False)
    kinds: tuple[str, ...] = field(init=False)
    struct: struct.Struct = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pairs = [item.split(":") for item in self.spec.split()]
        object.__setattr__(self, "names", tuple(name for name, _ in pairs))
        object.__setattr__(self, "kinds", tuple(kind for _, kind in pairs))
        fmt = "<" + "".join(_FORMAT_OF[kind] for kind in self.kinds)
        object.__setattr__(self, "struct", struct.Struct(fmt))

    @property
    def size(self) -> int:
        """Bytes on the wire."""
        return self.struct.size

    def defaults(self) -> dict[str, Value]:
        """Every field at zero (0, 0.0 or empty text)."""
        zero: dict[str, Value] = {"i": 0, "d": 0.0, "name": b"", "comment": b""}
        return {name: zero[kind] for name, kind in zip(self.names, self.kinds, strict=True)}

    def pack(self, values: Mapping[str, Value] | None = None) -> bytes:
        """The fields as bytes; fields not in ``values`` are zero.

        Raises
        ------
        KeyError
            If ``values`` names a field the layout does not have.
        struct.error
            If a value does not fit its field.
        """
        merged = self.defaults()
        for name, value in (values or {}).items():
            if name not in merged:
                raise KeyError(f"no field {name!r} in layout {self.spec!r}")
            merged[name] = value
        return self.struct.pack(*(merged[name] for name in self.names))

    def unpack(self, data: bytes | bytearray | memoryview) -> dict[str, Value]:
        """The fields of exactly :attr:`size` bytes."""
        return dict(zip(self.names, self.struct.unpack(data), strict=True))


def encode_text(text: str, length: int = 32) -> bytes:
    """``text`` as a NUL-terminated UTF-16LE ``unsigned short[length]`` (truncated to fit)."""
    return text[: length - 1].encode("utf-16-le").ljust(2 * length, b"\0")


def decode_text(raw: bytes) -> str:
    """A UTF-16LE ``unsigned short[]`` up to its first NUL character."""
    text = raw.decode("utf-16-le", errors="replace")
    return text.split("\0", 1)[0]


_NONE = Layout("")

# Data structs shared by several commands (ES_C_API_Def.h names).
SEARCH_PARAMS = Layout("dSearchRadius:d lTimeOut:i")
ADM_PARAMS = Layout("dTargetStabilityTolerance:d lRetryTimeFrame:i lNumberOfRetrys:i")
STATIONARY_MODE = Layout("lMeasTime:i bUseADM:i")
CONTINUOUS_TIME_MODE = Layout("lTimeSeparation:i lNumberOfPoints:i bUseRegion:i regionType:i")
CONTINUOUS_DISTANCE_MODE = Layout("dSpatialDistance:d lNumberOfPoints:i bUseRegion:i regionType:i")
CENTER_MODE = Layout("dSpatialDistance:d lNumberOfPoints:i bFixRadius:i dRadius:d")
GRID_MODE = Layout("dVal1:d dVal2:d dVal3:d lNumberOfPoints:i bUseRegion:i regionType:i")
SYSTEM_SETTINGS = Layout(
    "weatherMonitorStatus:i bApplyTransformationParams:i bApplyStationOrientationParams:i "
    "bKeepLastPosition:i bSendUnsolicitedMessages:i bSendReflectorPositionData:i "
    "bTryMeasurementMode:i bHasNivel:i bHasVideoCamera:i"
)
SYSTEM_UNITS = Layout("lenUnitType:i angUnitType:i tempUnitType:i pressUnitType:i humUnitType:i")
ENVIRONMENT = Layout("dTemperature:d dPressure:d dHumidity:d")
REFRACTION = Layout("dIfmRefractionIndex:d dAdmRefractionIndex:d")
STATION_ORIENTATION = Layout("dVal1:d dVal2:d dVal3:d dRot1:d dRot2:d dRot3:d")
TRANSFORMATION = Layout("dVal1:d dVal2:d dVal3:d dRot1:d dRot2:d dRot3:d dScale:d")
BOX_REGION = Layout("dP1Val1:d dP1Val2:d dP1Val3:d dP2Val1:d dP2Val2:d dP2Val3:d")
SPHERE_REGION = Layout("dVal1:d dVal2:d dVal3:d dRadius:d")
CAMERA_PARAMS = Layout("iContrast:i iBrightness:i iSaturation:i")
TRANSFORMATION_VALUES = (
    "dTransVal1:d dTransVal2:d dTransVal3:d dRotVal1:d dRotVal2:d dRotVal3:d dScale:d "
    "dTransStdVal1:d dTransStdVal2:d dTransStdVal3:d dRotStdVal1:d dRotStdVal2:d "
    "dRotStdVal3:d dScaleStd:d"
)
TRANSFORMATION_INPUT = Layout("resultType:i " + TRANSFORMATION_VALUES)
TRANSFORMATION_POINT = Layout(
    "dVal1:d dVal2:d dVal3:d dStd1:d dStd2:d dStd3:d dCovar12:d dCovar13:d dCovar23:d"
)
EXTERN_TRIGGER_PARAMS = Layout("clockTransition:i triggerMode:i startSignal:i lMinimalTimeDelay:i")
SYSTEM_STATUS = Layout(
    "lastResultStatus:i trackerProcessorStatus:i laserStatus:i admStatus:i "
    "iMajorVersionNumber:i iMinorVersionNumber:i iBuildNumber:i weatherMonitorStatus:i "
    "lFlagsValue:i lTrackerSerialNumber:i"
)
REFLECTORS = Layout(
    "iTotalReflectors:i iInternalReflectorId:i targetType:i dSurfaceOffset:d cReflectorName:name"
)
PROBES = Layout(
    "iTotalProbes:i iInternalProbeId:i lSerialNumber:i probeType:i iNumberOfFields:i "
    "cName:name cComment:comment"
)
TIP_ADAPTERS = Layout(
    "iTotalTipAdapters:i iInternalTipAdapterId:i lAssemblyId:i lSerialNumberLowPart:i "
    "lSerialNumberHighPart:i tipType:i dRadius:d dLength:d cName:name cComment:comment"
)
LONG_SYSTEM_PARAM = Layout("systemParam:i lParameter:i")
DOUBLE_SYSTEM_PARAM = Layout("systemParam:i dParameter:d")
FIRMWARE_AND_SERIAL = Layout(
    "iFirmwareMajorVersionNumber:i iFirmwareMinorVersionNumber:i lSerialNumber:i"
)


@dataclass(frozen=True)
class CommandSpec:
    """One ``ES_Command``: code, C name, parameter layout and answer layout."""

    code: int
    name: str
    parameters: Layout
    answer: Layout

    @property
    def command_size(self) -> int:
        """``lPacketSize`` of the command (``BasicCommandCT`` is 12 bytes)."""
        return 12 + self.parameters.size

    @property
    def answer_size(self) -> int:
        """``lPacketSize`` of the answer (``BasicCommandRT`` is 16 bytes)."""
        return 16 + self.answer.size


def _spec(
    code: int, name: str, parameters: Layout | str = _NONE, answer: Layout | str = _NONE
) -> CommandSpec:
    p = parameters if isinstance(parameters, Layout) else Layout(parameters)
    a = answer if isinstance(answer, Layout) else Layout(answer)
    return CommandSpec(code, "ES_C_" + name, p, a)


_SPECS = (
    _spec(0, "ExitApplication"),
    _spec(1, "GetSystemStatus", answer=SYSTEM_STATUS),
    _spec(2, "GetTrackerStatus", answer="trackerStatus:i"),
    _spec(3, "SetTemperatureRange", "temperatureRange:i"),
    _spec(4, "GetTemperatureRange", answer="temperatureRange:i"),
    _spec(5, "SetUnits", SYSTEM_UNITS),
    _spec(6, "GetUnits", answer=SYSTEM_UNITS),
    _spec(7, "Initialize"),
    _spec(8, "ReleaseMotors"),
    _spec(9, "ActivateCameraView"),
    _spec(10, "Park"),
    _spec(11, "SwitchLaser", "bIsOn:i"),
    _spec(12, "SetStationOrientationParams", STATION_ORIENTATION),
    _spec(13, "GetStationOrientationParams", answer=STATION_ORIENTATION),
    _spec(14, "SetTransformationParams", TRANSFORMATION),
    _spec(15, "GetTransformationParams", answer=TRANSFORMATION),
    _spec(16, "SetBoxRegionParams", BOX_REGION),
    _spec(17, "GetBoxRegionParams", answer=BOX_REGION),
    _spec(18, "SetSphereRegionParams", SPHERE_REGION),
    _spec(19, "GetSphereRegionParams", answer=SPHERE_REGION),
    _spec(20, "SetEnvironmentParams", ENVIRONMENT),
    _spec(21, "GetEnvironmentParams", answer=ENVIRONMENT),
    _spec(22, "SetRefractionParams", REFRACTION),
    _spec(23, "GetRefractionParams", answer=REFRACTION),
    _spec(24, "SetMeasurementMode", "measMode:i"),
    _spec(25, "GetMeasurementMode", answer="measMode:i"),
    _spec(26, "SetCoordinateSystemType", "coordSysType:i"),
    _spec(27, "GetCoordinateSystemType", answer="coordSysType:i"),
    _spec(28, "SetStationaryModeParams", STATIONARY_MODE),
    _spec(29, "GetStationaryModeParams", answer=STATIONARY_MODE),
    _spec(30, "SetContinuousTimeModeParams", CONTINUOUS_TIME_MODE),
    _spec(31, "GetContinuousTimeModeParams", answer=CONTINUOUS_TIME_MODE),
    _spec(32, "SetContinuousDistanceModeParams", CONTINUOUS_DISTANCE_MODE),
    _spec(33, "GetContinuousDistanceModeParams", answer=CONTINUOUS_DISTANCE_MODE),
    _spec(34, "SetSphereCenterModeParams", CENTER_MODE),
    _spec(35, "GetSphereCenterModeParams", answer=CENTER_MODE),
    _spec(36, "SetCircleCenterModeParams", CENTER_MODE),
    _spec(37, "GetCircleCenterModeParams", answer=CENTER_MODE),
    _spec(38, "SetGridModeParams", GRID_MODE),
    _spec(39, "GetGridModeParams", answer=GRID_MODE),
    _spec(40, "SetReflector", "iInternalReflectorId:i"),
    _spec(41, "GetReflector", answer="iInternalReflectorId:i"),
    _spec(42, "GetReflectors", answer=REFLECTORS),
    _spec(43, "SetSearchParams", SEARCH_PARAMS),
    _spec(44, "GetSearchParams", answer=SEARCH_PARAMS),
    _spec(45, "SetAdmParams", ADM_PARAMS),
    _spec(46, "GetAdmParams", answer=ADM_PARAMS),
    _spec(47, "SetSystemSettings", SYSTEM_SETTINGS),
    _spec(48, "GetSystemSettings", answer=SYSTEM_SETTINGS),
    _spec(49, "StartMeasurement"),
    _spec(51, "StartNivelMeasurement"),
    _spec(52, "StopMeasurement"),
    _spec(53, "ChangeFace"),
    _spec(54, "GoBirdBath"),
    _spec(55, "GoPosition", "dVal1:d dVal2:d dVal3:d bUseADM:i"),
    _spec(56, "GoPositionHVD", "dHzAngle:d dVtAngle:d dDistance:d bUseADM:i"),
    _spec(57, "PositionRelativeHV", "dHzVal:d dVtVal:d"),
    _spec(58, "PointLaser", "dVal1:d dVal2:d dVal3:d"),
    _spec(59, "PointLaserHVD", "dHzAngle:d dVtAngle:d dDistance:d"),
    _spec(60, "MoveHV", "iHzSpeed:i iVtSpeed:i"),
    _spec(61, "GoNivelPosition", "nivelPosition:i"),
    _spec(62, "GoLastMeasuredPoint"),
    _spec(63, "FindReflector", "dAproxDistance:d"),
    _spec(65, "LookForTarget", "dVal1:d dVal2:d dVal3:d dSearchRadius:d", "dHzAngle:d dVtAngle:d"),
    _spec(66, "GetDirection", answer="dHzAngle:d dVtAngle:d"),
    _spec(67, "CallOrientToGravity", answer="dOmega:d dPhi:d"),
    _spec(68, "ClearTransformationNominalPointList"),
    _spec(69, "ClearTransformationActualPointList"),
    _spec(70, "AddTransformationNominalPoint", TRANSFORMATION_POINT),
    _spec(71, "AddTransformationActualPoint", TRANSFORMATION_POINT),
    _spec(72, "SetTransformationInputParams", TRANSFORMATION_INPUT),
    _spec(73, "GetTransformationInputParams", answer=TRANSFORMATION_INPUT),
    _spec(
        74,
        "CallTransformation",
        answer=TRANSFORMATION_VALUES + " dRMS:d dMaxDev:d dVarianceFactor:d",
    ),
    _spec(
        75,
        "GetTransformedPoints",
        answer="iTotalPoints:i dVal1:d dVal2:d dVal3:d dStd1:d dStd2:d dStd3:d dStdTotal:d "
        "dCovar12:d dCovar13:d dCovar23:d dResidualVal1:d dResidualVal2:d dResidualVal3:d",
    ),
    _spec(76, "ClearDrivePointList"),
    _spec(77, "AddDrivePoint", "iInternalReflectorId:i dVal1:d dVal2:d dVal3:d"),
    _spec(78, "CallIntermediateCompensation", answer="dTotalRMS:d dMaxDev:d lWarningFlags:i"),
    _spec(79, "SetCompensation", "iInternalCompensationId:i"),
    _spec(80, "SetStatisticMode", "stationaryMeasurements:i continuousMeasurements:i"),
    _spec(81, "GetStatisticMode", answer="stationaryMeasurements:i continuousMeasurements:i"),
    _spec(82, "GetStillImage", "imageFileType:i", "imageFiletype:i lFileSize:i"),
    _spec(83, "SetCameraParams", CAMERA_PARAMS),
    _spec(84, "GetCameraParams", answer=CAMERA_PARAMS),
    _spec(85, "GetCompensation", answer="iInternalCompensationId:i"),
    _spec(
        86,
        "GetCompensations",
        answer="iTotalCompensations:i iInternalCompensationId:i cTrackerCompensationName:name "
        "cTrackerCompensationComment:comment cADMCompensationName:name "
        "bHasMeasurementCameraMounted:i",
    ),
    _spec(
        87,
        "CheckBirdBath",
        answer="dInitialHzAngle:d dInitialVtAngle:d dInitialDistance:d dHzAngleDiff:d "
        "dVtAngleDiff:d dDistanceDiff:d",
    ),
    _spec(
        88,
        "GetTrackerDiagnostics",
        answer="dTrkPhotoSensorXVal:d dTrkPhotoSensorYVal:d dTrkPhotoSensorIVal:d "
        "dRefPhotoSensorXVal:d dRefPhotoSensorYVal:d dRefPhotoSensorIVal:d "
        "dADConverterRange:d dServoControlPointX:d dServoControlPointY:d dLaserLightRatio:d "
        "iLaserControlMode:i dSensorInsideTemperature:d iLCPRunTime:i iLaserTubeRunTime:i",
    ),
    _spec(89, "GetADMInfo", answer=FIRMWARE_AND_SERIAL),
    _spec(
        90,
        "GetTPInfo",
        answer="iTPBootMajorVersionNumber:i iTPBootMinorVersionNumber:i "
        "iTPFirmwareMajorVersionNumber:i iTPFirmwareMinorVersionNumber:i "
        "iLCPFirmwareMajorVersionNumber:i iLCPFirmwareMinorVersionNumber:i "
        "trackerprocessorType:i microProcessorType:i iMicroProcessorClockSpeed:i "
        "laserTrackerSensorType:i",
    ),
    _spec(91, "GetNivelInfo", answer=FIRMWARE_AND_SERIAL),
    _spec(92, "SetLaserOnTimer", "iLaserOnTimeOffsetHour:i iLaserOnTimeOffsetMinute:i"),
    _spec(93, "GetLaserOnTimer", answer="iLaserOnTimeOffsetHour:i iLaserOnTimeOffsetMinute:i"),
    _spec(
        94,
        "ConvertDisplayCoordinates",
        "conversionType:i dVal1:d dVal2:d dVal3:d",
        "dVal1:d dVal2:d dVal3:d",
    ),
    _spec(95, "GoBirdBath2", "bClockWise:i"),
    _spec(96, "SetTriggerSource", "triggerSource:i"),
    _spec(97, "GetTriggerSource", answer="triggerSource:i"),
    _spec(98, "GetFace", answer="trackerFace:i"),
    _spec(
        99,
        "GetCameras",
        answer="iTotalCameras:i iInternalCameraId:i lSerialNumber:i cameraType:i cName:name "
        "cComment:comment",
    ),
    _spec(100, "GetCamera", answer="iInternalCameraId:i bMeasurementCameraIsMounted:i"),
    _spec(101, "SetMeasurementCameraMode", "cameraMode:i"),
    _spec(102, "GetMeasurementCameraMode", answer="cameraMode:i"),
    _spec(103, "GetProbes", answer=PROBES),
    _spec(104, "GetProbe", answer="iInternalProbeId:i"),
    _spec(105, "GetTipAdapters", answer=TIP_ADAPTERS),
    _spec(106, "GetTipAdapter", answer="iInternalTipAdapterId:i iTipAdapterInterface:i"),
    _spec(
        107,
        "GetTCamToTrackerCompensations",
        answer="iTotalCompensations:i iInternalTCamToTrackerCompensationId:i "
        "iInternalTrackerCompensationId:i iInternalCameraId:i bIsActive:i "
        "lTrackerSerialNumber:i cTCamToTrackerCompensationName:name "
        "cTCamToTrackerCompensationComment:comment",
    ),
    _spec(108, "GetTCamToTrackerCompensation", answer="iInternalTCamToTrackerCompensationId:i"),
    _spec(109, "SetTCamToTrackerCompensation", "iInternalTCamToTrackerCompensationId:i"),
    _spec(
        110,
        "GetProbeCompensations",
        answer="iTotalCompensations:i iInternalProbeCompensationId:i iInternalProbeId:i "
        "iFieldNumber:i bIsActive:i bMarkedForExport:i bPreliminary:i "
        "cProbeCompensationName:name cProbeCompensationComment:comment",
    ),
    _spec(111, "GetProbeCompensation", answer="iInternalProbeCompensationId:i"),
    _spec(112, "SetProbeCompensation", "iInternalProbeCompensationId:i"),
    _spec(
        113,
        "GetTipToProbeCompensations",
        answer="iTotalCompensations:i iInternalTipToProbeCompensationId:i "
        "iInternalTipAdapterId:i iTipAdapterInterface:i iInternalProbeCompensationId:i "
        "bMarkedForExport:i cTipToProbeCompensationName:name "
        "cTipToProbeCompensationComment:comment",
    ),
    _spec(114, "GetTipToProbeCompensation", answer="iInternalTipToProbeCompensationId:i"),
    _spec(115, "SetExternTriggerParams", EXTERN_TRIGGER_PARAMS),
    _spec(116, "GetExternTriggerParams", answer=EXTERN_TRIGGER_PARAMS),
    _spec(
        117,
        "GetErrorEllipsoid",
        "dCoord1:d dCoord2:d dCoord3:d dStdDev1:d dStdDev2:d dStdDev3:d dCovar12:d "
        "dCovar13:d dCovar23:d",
        "dStdDevX:d dStdDevY:d dStdDevZ:d dRotationAngleX:d dRotationAngleY:d dRotationAngleZ:d",
    ),
    _spec(
        118,
        "GetMeasurementCameraInfo",
        answer="iFirmwareMajorVersionNumber:i iFirmwareMinorVersionNumber:i lSerialNumber:i "
        "cameraType:i cName:name lCompensationIdNumber:i lZoomSerialNumber:i "
        "lZoomAdjustmentIdNumber:i lZoom2DCompensationIdNumber:i "
        "lZoomProjCenterCompIdNumber:i dMaxDistance:d dMinDistance:d lNrOfPixelsX:i "
        "lNrOfPixelsY:i dPixelSizeX:d dPixelSizeY:d lMaxDataRate:i",
    ),
    _spec(
        119,
        "GetMeasurementProbeInfo",
        answer="iFirmwareMajorVersionNumber:i iFirmwareMinorVersionNumber:i lSerialNumber:i "
        "probeType:i lCompensationIdNumber:i lActiveField:i connectionType:i "
        "lNumberOfTipAdapters:i probeButtonType:i lNumberOfFields:i "
        "bHasWideAngleReceiver:i lNumberOfTipDataSets:i lNumberOfMelodies:i "
        "lNumberOfLoudnesSteps:i",
    ),
    _spec(120, "SetLongSystemParameter", LONG_SYSTEM_PARAM),
    _spec(121, "GetLongSystemParameter", "systemParam:i", LONG_SYSTEM_PARAM),
    _spec(122, "GetMeasurementStatusInfo", answer="lastResultStatus:i lMeasurementStatusInfo:i"),
    _spec(
        123,
        "GetCompensations2",
        answer="iTotalCompensations:i iInternalCompensationId:i cTrackerCompensationName:name "
        "cTrackerCompensationComment:comment cADMCompensationName:name "
        "cADMCompensationComment:comment bHasMeasurementCameraMounted:i bIsActive:i",
    ),
    _spec(124, "GetCurrentPrismPosition", answer="dVal1:d dVal2:d dVal3:d"),
    _spec(125, "SetDoubleSystemParameter", DOUBLE_SYSTEM_PARAM),
    _spec(126, "GetDoubleSystemParameter", "systemParam:i", DOUBLE_SYSTEM_PARAM),
    _spec(127, "GetObjectTemperature", answer="dObjectTemperature:d"),
    _spec(
        128,
        "GetTriggerBoardInfo",
        answer="triggerCardType:i lFPGAVersion:i lMaxTriggerFrequency:i lErrorCode:i",
    ),
    _spec(
        129,
        "GetOverviewCameraInfo",
        answer="cameraType:i cCameraName:name bIsColorCamera:i dFocalLength:d "
        "dHorizontalChipSize:d dVerticalChipSize:d bMirrorImageHz:i bMirrorImageVt:i",
    ),
    _spec(130, "ClearCommandQueue", "clearQueueType:i"),
    _spec(
        131,
        "GetADMInfo2",
        answer="admType:i cADMName:name lSerialNumber:i iFirmwareMajorVersionNumber:i "
        "iFirmwareMinorVersionNumber:i dMaxDistance:d dMinDistance:d iMaxDataRate:i "
        "dAccuracyADMDistance:d",
    ),
    _spec(
        132,
        "GetTrackerInfo",
        answer="trackerType:i cTrackerName:name lSerialNumber:i lCompensationIdNumber:i "
        "bHasADM:i bHasOverviewCamera:i bHasNivel:i dNivelMountOffset:d dMaxDistance:d "
        "dMinDistance:d iMaxDataRate:i iNumberOfFaces:i dHzAngleRange:d dVtAngleRange:d "
        "accuracyModel:i iMajLCPFirmwareVersion:i iMinLCPFirmwareVersion:i",
    ),
    _spec(
        133,
        "GetNivelInfo2",
        answer="nivelType:i cNivelName:name lSerialNumber:i iFirmwareMajorVersionNumber:i "
        "iFirmwareMinorVersionNumber:i dMeasurementRange:d dMeasurementAccuracyOffset:d "
        "dMeasurementAccuracyFactor:d",
    ),
    _spec(134, "RestoreStartupConditions"),
    _spec(135, "GoAndMeasure", "dVal1:d dVal2:d dVal3:d"),
    _spec(
        136,
        "GetTipToProbeCompensations2",
        answer="iTotalCompensations:i iInternalTipToProbeCompensationId:i "
        "iInternalTipAdapterId:i iTipAdapterInterface:i iInternalProbeCompensationId:i "
        "bMarkedForExport:i compensationType:i cTipToProbeCompensationName:name "
        "cTipToProbeCompensationComment:comment cShankCompensationName:name",
    ),
    _spec(137, "SetTipAdapter", "iInternalTipAdapterId:i"),
    _spec(
        138,
        "GetATRInfo",
        answer="atrType:i cATRName:name lMajFirmwareVersion:i lMinFirmwareVersion:i "
        "lBuildFirmwareVersion:i lHardwareVersion:i lErrorcode:i lFPGAVersion:i "
        "dMaxDistance:d dMinDistance:d dFieldOfView:d dMaxTrackingSpeed:d",
    ),
    _spec(
        139,
        "GetMeteoStationInfo",
        answer="meteoStationType:i cIdentifier:name iFirmwareMajorVersionNumber:i "
        "iFirmwareMinorVersionNumber:i",
    ),
    _spec(
        140,
        "GetAT4xxInfo",
        answer="trackerType:i cTrackerName:name lSerialNumber:i lMajorFirmwareVersion:i "
        "lMinorFirmwareVersion:i lProcessorBoardFWBuildNumber:i lSensorBoardFWBuildNumber:i "
        "lMajorOSVersion:i lMinorOSVersion:i lMajorServerSoftwareVersion:i "
        "lMinorServerSoftwareVersion:i lServerSoftwareBuildNumber:i wlanType:i xscaleType:i "
        "lMinMeasureTime:i dMinDistance:d dMaxDistance:d dStdDevDistOffsetADM:d "
        "dStdDevAngleConst:d dStdDevAngleOffset:d dStdDevAngleFactor:d",
    ),
    _spec(142, "GetSystemSoftwareVersion", answer="cSoftwareVersion:name"),
)

#: Every command of ``ES_Command`` (TPI 3.6) by code; ``ES_C_Unknown`` (64) is a marker of
#: the enum, not a command, and codes 50 and 141 are not assigned.
COMMANDS: dict[int, CommandSpec] = {spec.code: spec for spec in _SPECS}


def command_name(code: int) -> str:
    """``ES_C_<name>`` of a command code, or ``"command <code>"`` for an unknown one."""
    spec = COMMANDS.get(code)
    return spec.name if spec is not None else f"command {code}"


# ---------------------------------------------------------------------------------------
# Result packets: the layout after ``ReturnDataT`` (header 8 bytes + status 4 bytes).

#: Bytes of ``ReturnDataT``, the start of every result packet.
RETURN_DATA_SIZE = 12

SINGLE_MEAS_RESULT = Layout(
    "measMode:i bIsTryMode:i dVal1:d dVal2:d dVal3:d dStd1:d dStd2:d dStd3:d dStdTotal:d "
    "dPointingError1:d dPointingError2:d dPointingError3:d dAprioriStd1:d dAprioriStd2:d "
    "dAprioriStd3:d dAprioriStdTotal:d dTemperature:d dPressure:d dHumidity:d"
)
SINGLE_MEAS_RESULT_2 = Layout(
    "measMode:i bIsTryMode:i dVal1:d dVal2:d dVal3:d dStd1:d dStd2:d dStd3:d dStdTotal:d "
    "dCovar12:d dCovar13:d dCovar23:d dPointingErrorH:d dPointingErrorV:d "
    "dPointingErrorD:d dAprioriStd1:d dAprioriStd2:d dAprioriStd3:d dAprioriStdTotal:d "
    "dAprioriCovar12:d dAprioriCovar13:d dAprioriCovar23:d dTemperature:d dPressure:d "
    "dHumidity:d"
)
PROBE_STATIONARY_RESULT = Layout(
    "measMode:i bIsTryMode:i triggerStatus:i lRotationStatus:i iInternalProbeId:i "
    "iFieldNumber:i tipStatus:i iInternalTipAdapterId:i iTipAdapterInterface:i "
    "dPosition1:d dPosition2:d dPosition3:d dStdDevPosition1:d dStdDevPosition2:d "
    "dStdDevPosition3:d dStdDevPositionTotal:d dCovarPosition12:d dCovarPosition13:d "
    "dCovarPosition23:d dAprioriStdDevPosition1:d dAprioriStdDevPosition2:d "
    "dAprioriStdDevPosition3:d dAprioriStdDevPositionTotal:d dAprioriCovarPosition12:d "
    "dAprioriCovarPosition13:d dAprioriCovarPosition23:d dQuaternion0:d dQuaternion1:d "
    "dQuaternion2:d dQuaternion3:d dRotationAngleX:d dRotationAngleY:d dRotationAngleZ:d "
    "dStdDevRotationAngleX:d dStdDevRotationAngleY:d dStdDevRotationAngleZ:d "
    "dStdDevRotationAngleTotal:d dCovarRotationAngleXY:d dCovarRotationAngleXZ:d "
    "dCovarRotationAngleYZ:d dAprioriStdDevRotationAngleX:d dAprioriStdDevRotationAngleY:d "
    "dAprioriStdDevRotationAngleZ:d dAprioriStdDevRotationAngleTotal:d "
    "dAprioriCovarRotationAngleXY:d dAprioriCovarRotationAngleXZ:d "
    "dAprioriCovarRotationAngleYZ:d dTemperature:d dPressure:d dHumidity:d"
)
MULTI_MEAS_RESULT = Layout(
    "lNumberOfResults:i measMode:i bIsTryMode:i dTemperature:d dPressure:d dHumidity:d"
)
MEAS_VALUE = Layout("status:i lTime1:i lTime2:i dVal1:d dVal2:d dVal3:d")
MEAS_VALUE_2 = Layout(
    "status:i lTime1:i lTime2:i dVal1:d dVal2:d dVal3:d dAprioriStd1:d dAprioriStd2:d "
    "dAprioriStd3:d dAprioriStdTotal:d dAprioriCovar12:d dAprioriCovar13:d dAprioriCovar23:d"
)
NIVEL_RESULT = Layout("nivelStatus:i dXTilt:d dYTilt:d dNivelTemperature:d")
REFLECTOR_POS_RESULT = Layout("dVal1:d dVal2:d dVal3:d")
PROBE_POS_RESULT = Layout(
    "lRotationStatus:i tipStatus:i iInternalTipAdapterId:i iTipAdapterInterface:i "
    "dPosition1:d dPosition2:d dPosition3:d dQuaternion0:d dQuaternion1:d dQuaternion2:d "
    "dQuaternion3:d dRotationAngleX:d dRotationAngleY:d dRotationAngleZ:d"
)


@dataclass(frozen=True)
class ResultSpec:
    """A result data type: the fixed part after ``ReturnDataT`` and, for the packets of
    continuous 3D modes, the layout of each of its ``lNumberOfResults`` records."""

    packet_type: int
    name: str
    fixed: Layout
    record: Layout | None = None


#: Result packets by ``ES_DataType`` (data type 5, the continuous 6DoF packet, has its own
#: typed message in the codec).
RESULTS: dict[int, ResultSpec] = {
    spec.packet_type: spec
    for spec in (
        ResultSpec(2, "SingleMeasResultT", SINGLE_MEAS_RESULT),
        ResultSpec(3, "MultiMeasResultT", MULTI_MEAS_RESULT, MEAS_VALUE),
        ResultSpec(4, "ProbeStationaryResultT", PROBE_STATIONARY_RESULT),
        ResultSpec(6, "NivelResultT", NIVEL_RESULT),
        ResultSpec(7, "ReflectorPosResultT", REFLECTOR_POS_RESULT),
        ResultSpec(9, "SingleMeasResult2T", SINGLE_MEAS_RESULT_2),
        ResultSpec(10, "MultiMeasResult2T", MULTI_MEAS_RESULT, MEAS_VALUE_2),
        ResultSpec(11, "ProbePosResultT", PROBE_POS_RESULT),
    )
}
