"""Environment, disturbance and sensor models (pure numpy): :mod:`ads.models.environment`,
:mod:`ads.models.disturbance`, :mod:`ads.models.sensors`."""
