"""Converters from recordings (simulation, RH20T folders, synthetic scenes, ...) into `Episode` objects."""
