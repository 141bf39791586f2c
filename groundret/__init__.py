"""groundret: retrieval and initial localization for ground cameras."""
__version__ = "0.1.0"
