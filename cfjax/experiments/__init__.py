"""Experiment configs and launchers for cfjax."""
