"""Evaluation: the R_x@k metrics, the ``evaluate`` stage and the ``benchmark`` of every method."""
