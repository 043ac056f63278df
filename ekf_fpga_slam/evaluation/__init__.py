"""Accuracy evaluation of recorded runs and the report figures."""
from __future__ import annotations
