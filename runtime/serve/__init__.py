"""The robot's service: frame sources (camera, folder, bag), the odometry input, systemd notification, and the service loop."""
