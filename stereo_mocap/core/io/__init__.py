"""Readers for other tools' files: Pose2Sim/anipose calibrations, OpenPose JSON, TRC markers."""
