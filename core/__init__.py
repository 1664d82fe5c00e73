"""The base layer every other package shares: errors, units, angles, the airfield and its runway frame, the
aircraft state and setpoint types, and the pure kinematic dynamics. It imports nothing else of the project."""
