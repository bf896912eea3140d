"""Reference trajectories (pure): lemniscate, circle, line, hold, waypoints."""

from .base import (TRAJECTORIES, Circle, Heading, Hold, Lemniscate, Line, RefSample, Trajectory,
                   TrajectoryError, Waypoints, make_trajectory)

__all__ = ["TRAJECTORIES", "Circle", "Heading", "Hold", "Lemniscate", "Line", "RefSample",
           "Trajectory", "TrajectoryError", "Waypoints", "make_trajectory"]
