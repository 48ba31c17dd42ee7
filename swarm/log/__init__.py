"""Logs and results: MCAP recording and reading, the run summary, the analysis and figures."""
