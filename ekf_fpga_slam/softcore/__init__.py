"""The soft-core (the paper's embedded processor): models, association, offload client."""
from __future__ import annotations
