"""groundviz: the inspection app (Rerun recordings and a Viser web viewer)."""
