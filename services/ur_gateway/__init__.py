"""The UR gateway: the sim's Zenoh keys bridged to a real UR5 over RTDE (ur_rtde), in the shape of ros2_control's
hardware interface and the UR driver (its modules: docs/ARCHITECTURE.md, "The UR gateway")."""
