"""The simulator: worlds (`sim.world`), the robot body (`sim.body`), the lidar model (`sim.lidar`) and the
device emulators (`sim.devices`). Imports runtime and firmware_bridge, never training or harness."""
