"""Geometry: exact footprint overlap (SPEC section 2) and rigid 2-D transforms."""
