"""The default training config, under the name configs of your own have imported it by.

The values live in `configs/default.py` (installed as `borejax.configs.default`); a new config
imports that module, as the shipped variants do.
"""

from borejax.configs.default import get_config as base_config

__all__ = ["base_config"]
