"""The emulated FPGA accelerator: banked store, PE array, state machine, timing model."""
from __future__ import annotations
