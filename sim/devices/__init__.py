"""Byte-exact device emulators on ptys: the RPLidar and the Kobuki, their faults, and `lidarpilot emulate`."""
