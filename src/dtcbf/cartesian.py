"""Barriers on a robot frame's position (Pinocchio): :mod:`dtcbf.constraints.cartesian`,
importable as ``dtcbf.cartesian``."""

from __future__ import annotations

from .constraints.cartesian import (
    FrameBarrier,
    frame_above,
    frame_box,
    frame_half_space,
    frame_sphere_keepout,
)

__all__ = ["FrameBarrier", "frame_half_space", "frame_above", "frame_box", "frame_sphere_keepout"]
