"""Pose fusion, next-best-view planning and the daemon that flies the drone."""
