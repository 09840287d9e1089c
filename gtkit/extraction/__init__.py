"""Marker extraction: stereo frame pairs to 3-D marker positions (``gtkit extract``)."""
