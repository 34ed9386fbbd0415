"""Shared foundations: the config schema, the scene model, atomic file writes, the demo scene."""
