"""Perception: what the robot's sensors report (range scans) turned into obstacles of
``kcpmpc.world``'s kinds and tracks across scans, every control step."""
__all__: list = []
