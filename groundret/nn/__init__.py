"""Nearest-neighbour search: the embedding indexes of retrieval and the descriptor search of localization."""
