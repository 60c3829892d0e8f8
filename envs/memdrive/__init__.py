"""memdrive: memory-dependent intersection scenarios on highway-env (numpy + gymnasium only)."""
