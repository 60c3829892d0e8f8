"""`python -m compact_agent` runs the command line."""

import sys

from compact_agent.cli import main

sys.exit(main())
