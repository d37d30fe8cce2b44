"""Policies: LightningModules that share `DiffusionPolicy`."""

from cage.policies.base import DiffusionPolicy
from cage.policies.cage import CAGE
from cage.policies.dp import DP
from cage.policies.rise_lite import RISELite

__all__ = ["CAGE", "DP", "DiffusionPolicy", "RISELite"]
