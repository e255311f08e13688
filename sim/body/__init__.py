"""The robot's body in a pymunk space (`robot`) and one world, body and lidar on a shared clock (`simulation`)."""
