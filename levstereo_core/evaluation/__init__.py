"""Offline evaluation: the paper's experiments (tables, LiDAR-offset sweep, qualitative panels) as a command."""
