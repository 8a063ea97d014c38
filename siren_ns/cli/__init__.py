"""Command-line tools: ns-siren-register, ns-siren-finetune."""
