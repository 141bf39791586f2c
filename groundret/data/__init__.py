"""Data: the Micro-GPS dataset reader and pose files, training pairs, images at model size, and the procedural generator (``synth``)."""
