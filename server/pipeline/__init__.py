"""Pipeline stages: each a function from a session's files to derived files."""
