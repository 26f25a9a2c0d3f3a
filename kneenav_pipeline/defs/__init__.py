"""Dagster wiring only: assets, checks, partitions, resources, IO manager, sensors, schedules, jobs.

Thin by design (DESIGN.md): each asset reads inputs, calls ``lib/``, writes outputs and returns
metadata. No heavy import (torch, open3d, cv2, pyrealsense2) at module top.
"""
