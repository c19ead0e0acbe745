"""A stereo event-camera + spinning LiDAR simulator (``levstereo synth``)."""
