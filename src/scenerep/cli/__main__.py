"""`python -m scenerep.cli`: the same as the `scenerep` command."""

import sys

from scenerep.cli import main

sys.exit(main())
