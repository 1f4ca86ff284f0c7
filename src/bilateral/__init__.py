"""bilateral: a real-time controller for sampled-data bilateral teleoperation."""

__version__ = "0.1.0"
