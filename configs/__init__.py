"""borejax's training configs; installed as `borejax.configs` (`--config NAME` picks one by name)."""
