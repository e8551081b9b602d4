"""hierloc: hierarchical visual localization on the robot (runtime package, no torch)."""

__version__ = "0.1.0"
