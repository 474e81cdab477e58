"""Where results go: rerun recordings, tables (pandas), figures (matplotlib)."""
