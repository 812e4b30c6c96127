"""The headless worker: site settings and the status line (the entry point is ``run_projection.py``)."""
