"""Priors: VGGT given the intrinsics, poses and depth a user knows (per frame, each optional)."""

from .encoder import PRIORS, PriorEncoder
from .task import PriorsTask

__all__ = ["PRIORS", "PriorEncoder", "PriorsTask"]
