"""Asset definitions, one module per pipeline step."""
