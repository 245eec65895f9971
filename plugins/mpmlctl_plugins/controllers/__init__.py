"""Nominal-controller plugins."""
