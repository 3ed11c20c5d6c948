"""The rigged template head: its build script (build time) and run-time loader (``template.py``)."""
