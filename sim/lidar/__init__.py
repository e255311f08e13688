"""The driver-faithful RPLidar model (`model`) and the recorded statistics it is held to (`stats`)."""
