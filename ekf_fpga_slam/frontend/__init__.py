"""Landmark front-ends: raw sensor data (laser scans) → point-landmark detections."""
