"""estimate: Kalman estimation of deflection and tip force, live from Zenoh or offline."""
