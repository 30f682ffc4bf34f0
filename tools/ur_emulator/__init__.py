"""The UR emulator: a commissioning and test tool that speaks RTDE, the Dashboard and the script port as a UR
controller does (like URSim for UR's own drivers), so the gateway can be exercised without an arm."""
