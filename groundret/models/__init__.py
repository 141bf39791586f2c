"""Models: the backbone registry (image CNNs), the NetVLAD head over local features, the local-feature registry and the checkpoint format."""
