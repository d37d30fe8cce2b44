"""Policies: LightningModules that share `DiffusionPolicy`."""

from cage.policies.base import DiffusionPolicy
from cage.policies.cage import CAGE

__all__ = ["CAGE", "DiffusionPolicy"]
