"""The ROS 2 bridge: FASM's topics in rmw_zenoh's wire contract, spoken over Zenoh without a ROS installation."""
