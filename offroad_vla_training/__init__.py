"""Offline tooling: ORAD-3D and rosbag2 conversion, refinement, SFT/ORPO, evaluation."""
