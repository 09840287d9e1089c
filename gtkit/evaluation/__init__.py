"""Evaluation against the baselines, and the report (``gtkit evaluate``)."""
