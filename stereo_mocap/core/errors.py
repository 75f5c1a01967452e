"""The package's exceptions: one base class, so callers can catch everything we raise."""


class StereoMocapError(ValueError):
    """Base class for every error raised by stereo_mocap on bad input or configuration."""


class CalibrationError(StereoMocapError):
    """A camera calibration (camera_info YAML or in-memory model) is missing or malformed."""


class BvhError(StereoMocapError):
    """A BVH file cannot be parsed, or its joints cannot be mapped onto the skeleton."""


class PoseDataError(StereoMocapError):
    """A file of detected keypoints or 3D markers (OpenPose JSON, TRC) is missing or malformed."""


class CaptureError(StereoMocapError):
    """A camera, video file or image folder cannot be opened or read, or gives bad frames."""
