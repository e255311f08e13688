"""The RPLidar on the robot: the revolution type, and the reader that turns the serial stream into revolutions."""
