"""Command-line applications of tt1d; each module registers one `tt1d` sub-command."""
