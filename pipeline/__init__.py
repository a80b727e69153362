"""Bus Eco-CACC pipeline: fuel-model calibration, speed advice and the simulator study."""

__version__ = "0.1.0"
