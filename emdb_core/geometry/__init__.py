"""Rotations, rigid transforms and camera geometry (numpy and torch)."""
