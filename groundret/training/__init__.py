"""Training: the overlap losses, pair tables, samplers, augmentation, validation, one trainer per model family and the ``train`` command."""
