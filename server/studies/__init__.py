"""Offline studies over the core: estimator and controller evaluations, timings, the figures
command with its groups and rendering, and the plots of the CLI."""
