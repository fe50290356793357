"""DynoSLAM predictor package: see README; its core and node arrive with their issues."""
