"""The radar stand-in and the multi-UAV Kalman tracker (filterpy underneath)."""
