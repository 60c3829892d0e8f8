"""Training: behaviour cloning (with optional DAgger) and PPO fine-tuning, driven by YAML recipes."""
