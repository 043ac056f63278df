"""Conversions between the cores' numpy values and ROS 2 messages."""
from __future__ import annotations
