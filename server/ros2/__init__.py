"""ROS 2 over Zenoh (rmw_zenoh), no ROS installed: the `clearance ros2` bridge, its wire format and its messages."""
