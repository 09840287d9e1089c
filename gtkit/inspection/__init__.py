"""Looking at the ground truth: 3-D view, per-frame overlay, Rerun recording (``gtkit inspect``)."""
