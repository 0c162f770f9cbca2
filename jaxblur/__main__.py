"""`python -m jaxblur …`: the `jaxblur` command line (`jaxblur.cli`)."""

import sys

from .cli import main

sys.exit(main())
