"""Closed-loop evaluation: running episodes and reporting on them."""
