"""Bounded inverse-optimal tracking with a RHONN identifier (Ricalde & Sanchez, CDC 2003)."""
