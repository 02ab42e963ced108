"""`python -m valvejax COMMAND ...`: the same as the `valvejax` command."""

import sys

from ._cli.main import main

sys.exit(main())
