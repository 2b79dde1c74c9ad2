"""Sections of tools/bench.py, one module each (see tools/bench.py for the interface)."""
