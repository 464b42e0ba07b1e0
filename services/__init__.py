"""Line-server services: the calibration core, the solver service and the results service."""
