"""Command-line tools: ns-siren-register."""
