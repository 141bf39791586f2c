"""Retrieval: embedding, nearest-neighbour indexes, Bag-of-Words, the method registry, the ``retrieve`` stage and the BoW sweep."""
