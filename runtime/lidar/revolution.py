"""`Revolution`: one complete lidar revolution as the driver yielded it, with per-sample timestamps."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Revolution:
    """Samples of one revolution, in arrival order, exactly as `iter_measures()` decoded them.

    angle_deg: RPLidar angles, clockwise degrees from the device's forward mark.
    distance_mm: 0 means no return.
    t_s: monotonic arrival time of each sample (time.monotonic() on the robot, sim time in the sim).
    t_complete_s: arrival of the sample that proved the revolution complete (the next start flag).
    """

    angle_deg: np.ndarray
    distance_mm: np.ndarray
    quality: np.ndarray
    t_s: np.ndarray
    t_complete_s: float

    def __len__(self) -> int:
        return int(self.angle_deg.shape[0])

    @property
    def n_valid(self) -> int:
        return int(np.count_nonzero(self.distance_mm > 0))

    @classmethod
    def from_samples(
        cls, samples: list[tuple[int, float, float, float]], t_complete_s: float
    ) -> Revolution:
        """From (quality, angle_deg, distance_mm, t_s) tuples."""
        arr = np.asarray(samples, dtype=np.float64).reshape(-1, 4)
        return cls(
            angle_deg=arr[:, 1].copy(),
            distance_mm=arr[:, 2].copy(),
            quality=arr[:, 0].astype(np.int16),
            t_s=arr[:, 3].copy(),
            t_complete_s=float(t_complete_s),
        )
