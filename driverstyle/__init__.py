"""driverstyle: driver profiles from driving demonstrations (SUMO, Style BC, IDM calibration)."""

__version__ = "0.1.0"
