"""Frames in: the Frame type, ORAD-3D and rosbag2/MCAP readers, the synthetic world."""
