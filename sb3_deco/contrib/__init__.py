"""Machinery of particular studies, kept apart from the core library (which imports nothing from here)."""
