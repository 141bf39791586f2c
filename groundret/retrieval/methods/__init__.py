"""Retrieval methods, one module each; ``registry`` names them."""
