#!/usr/bin/env python
"""`borejax-convert` from a checkout: the code and its --help are in borejax/tools/convert_checkpoint.py."""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # a checkout, installed or not

from borejax import cli  # noqa: E402

if __name__ == "__main__":
    sys.exit(cli.convert())
