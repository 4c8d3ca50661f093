"""Simulator adapters behind one interface (:mod:`driverstyle.sim.base`)."""
