"""Localization: the map of reference keypoints, matching, voting and RANSAC, and the ``localize`` stage."""
