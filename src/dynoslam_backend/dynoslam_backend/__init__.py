"""DynoSLAM backend package: see README; its core and node arrive with their issues."""
