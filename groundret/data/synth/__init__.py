"""The procedural ground worlds: ``generate`` (in ``generate``) writes a dataset in the SPEC layout."""
