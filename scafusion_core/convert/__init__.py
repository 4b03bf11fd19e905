"""Checkpoint converters from public layouts to this package's parameter names."""
