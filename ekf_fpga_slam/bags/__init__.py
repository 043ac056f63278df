"""Bag I/O on rosbags (MCAP storage), the simulator and dataset converters."""
from __future__ import annotations
