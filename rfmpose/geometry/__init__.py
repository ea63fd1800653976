"""Geometry core: rotations, pose parameterisations, point clouds and boxes."""
