"""Ground station: MAVLink reception, lossless .tlog recording, the Rerun view, link statistics, alarms."""
