"""DynoSLAM tools: the `dynoslam` command line, launcher, MCAP recorder and replayer, node utilities."""
