"""Pure-numpy BLDC/PMSM simulator, vectorised over a batch of motors (no rclpy)."""

from .effects import Effects, EFFECT_NAMES
from .simulate import ClosedLoop, SimResult, simulate, simulate_recordings

__all__ = ["ClosedLoop", "Effects", "EFFECT_NAMES", "SimResult", "simulate", "simulate_recordings"]
