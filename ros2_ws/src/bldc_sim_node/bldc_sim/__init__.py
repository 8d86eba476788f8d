"""Pure-numpy BLDC/PMSM simulator, vectorised over a batch of motors (no rclpy)."""

from .effects import Effects, EFFECT_NAMES
from .simulate import SimResult, simulate, simulate_recordings

__all__ = ["Effects", "EFFECT_NAMES", "SimResult", "simulate", "simulate_recordings"]
