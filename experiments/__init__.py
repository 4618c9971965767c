"""Command-line faces of qttdm-jax: training, benchmarks, description and plots."""
