"""Registered scene sources (registry SOURCES)."""
