"""Piston-actuator backends, chosen by name (see the registry in this package)."""
