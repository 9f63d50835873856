"""cubesat-ads: attitude determination for a CubeSat with a sun sensor, a magnetometer and a gyro.

The package ``ads`` is the pure estimation core (attitude math, filters, models, the truth
simulator, studies) plus the shared vocabulary (sample types, the telemetry dialect) and the
command line.  Conventions are defined once, in :mod:`ads.rotations` (quaternions, frames) and
:mod:`ads.config` (sensor grades and noise defaults).
"""

__version__ = "0.1.0"
