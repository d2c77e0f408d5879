"""ELPS core."""
