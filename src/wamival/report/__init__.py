"""Reports of validation campaigns: tables, plots, HTML, and the words of the answers (Q1 / Q2)."""
