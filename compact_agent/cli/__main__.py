"""`python -m compact_agent.cli`: the same as `compact-agent`."""

import sys

from compact_agent.cli import main

sys.exit(main())
