"""levstereo_ros: thin rclpy nodes over levstereo_core, and message <-> numpy conversion."""
