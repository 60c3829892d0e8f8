"""The shipped training recipes (YAML package data of `compact_agent.recipes`; see `compact-agent recipes`)."""
