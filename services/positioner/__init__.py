"""Positioner: GNSS epochs in, tightly coupled GPS – 3D map position domains (fixes) out."""
