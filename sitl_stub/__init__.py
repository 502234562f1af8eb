"""A PX4-compatible MAVLink flight controller over the paper's quadrotor dynamics."""
