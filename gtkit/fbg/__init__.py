"""FBG logs: reading, validation, reference state, mode correction, features and plots."""
