"""Onboard off-road planner: VLM policy, trajectory text and the rclpy node."""
__version__ = '0.1.0'
