"""Deployment: the exported policy, the 50 Hz loop, the safety layer and the robot's transports."""
