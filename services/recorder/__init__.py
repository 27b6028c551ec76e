"""Recorder: writes every message of a vehicle's key space to a run folder, validated and counted."""
