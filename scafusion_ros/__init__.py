"""ROS 2 layer of SCAFusion: thin rclpy node, bag player and offline replay."""
