"""The ROS 2 nodes: thin rclpy wrappers over the pure cores (the only modules importing rclpy)."""
from __future__ import annotations
