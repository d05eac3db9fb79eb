"""Driving-log sources (highway-env, CommonRoad), windowing and sharded datasets."""
