"""Byte-exact device emulators on ptys: the RPLidar and the Kobuki, the pty line and the faults they
share, and `lidarpilot emulate`."""
