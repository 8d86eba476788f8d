"""Sim-to-real gap diagnosis: where the gap between the simulator and a real drive lies, which effect
of the simulator's library causes it, and how far it shrinks (`bldc diagnose`)."""
