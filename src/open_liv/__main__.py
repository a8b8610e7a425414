"""`python -m open_liv` runs the `liv` command (also under torchrun: `torchrun ... -m open_liv train ...`)."""

import sys

from .cli import console

sys.exit(console())
