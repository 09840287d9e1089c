"""The training table: pairing camera frames with FBG samples (``gtkit pair``)."""
