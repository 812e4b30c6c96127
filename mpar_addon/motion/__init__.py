"""The rig in motion: motion sources (IMU, odometry), their alignment with the camera, and the prediction of the rig's pose to the time a projector frame is shown."""
